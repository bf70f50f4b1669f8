//! No silent clear text: a client that carries a token speaks clear text only to loopback,
//! unless it was told to accept clear text (`--insecure`, `insecure = true`), and never when it
//! holds a CA. Pure logic apart from resolving a host name.

use std::net::{IpAddr, ToSocketAddrs};

/// Whether `addr` (`HOST:PORT`, or a URL of one) is this host: a loopback IP, `localhost`, or
/// a name that resolves to loopback addresses only. A name that does not resolve is not.
pub fn is_loopback(addr: &str) -> bool {
    let rest = addr.split_once("://").map_or(addr, |(_, r)| r);
    let hostport = rest.split('/').next().unwrap_or(rest);
    let Ok((host, port)) = psqd_run::config::network::split_host_port(hostport) else {
        return false;
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if let Ok(ip) = host.parse::<IpAddr>() {
        return ip.is_loopback();
    }
    if host.eq_ignore_ascii_case("localhost") {
        return true;
    }
    let port = port.and_then(|p| p.parse::<u16>().ok()).unwrap_or(0);
    match (host, port).to_socket_addrs() {
        Ok(addrs) => {
            let addrs: Vec<_> = addrs.collect();
            !addrs.is_empty() && addrs.iter().all(|a| a.ip().is_loopback())
        }
        Err(_) => false,
    }
}

/// Refuses what would send a token in clear text: an address of any scheme but `https://`
/// although a CA was given (`tls`), or, without one, an address beyond loopback unless `insecure`. `what` names
/// the peer in the message.
pub fn refuse_clear_text(what: &str, addr: &str, tls: bool, insecure: bool) -> Result<(), String> {
    if tls
        && let Some((scheme, _)) = addr.split_once("://")
        && !scheme.eq_ignore_ascii_case("https")
    {
        return Err(format!(
            "{what} {addr} is an {scheme}:// address, but a CA (--ca) was given: tonic would \
             speak clear text and the token would leave unencrypted. Give HOST:PORT or https://"
        ));
    }
    if !tls && !insecure && !is_loopback(addr) {
        return Err(format!(
            "{what} {addr} is not a loopback address and no CA (--ca) was given: the token \
             would cross the network in clear text. Give the run's CA, or pass --insecure (a \
             run with insecure = true) to accept clear text"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_is_a_loopback_ip_localhost_or_a_name_resolving_only_there() {
        for yes in [
            "127.0.0.1:50051",
            "http://127.0.0.1:1",
            "127.9.9.9:7",
            "[::1]:50051",
            "https://[::1]:9",
            "localhost:50051",
            "LOCALHOST:1",
        ] {
            assert!(is_loopback(yes), "{yes}");
        }
        for no in [
            "10.0.0.2:50051",
            "http://192.168.1.5:1",
            "[fd00::5]:9",
            "0.0.0.0:50051",
            "no-such-host.invalid:50051",
            "[::1:50051",
        ] {
            assert!(!is_loopback(no), "{no}");
        }
    }

    #[test]
    fn clear_text_beyond_loopback_or_http_with_a_ca_is_refused() {
        assert_eq!(
            refuse_clear_text("the learner", "127.0.0.1:5", false, false),
            Ok(())
        );
        assert_eq!(
            refuse_clear_text("the learner", "10.0.0.2:5", false, true),
            Ok(())
        );
        assert_eq!(
            refuse_clear_text("the learner", "10.0.0.2:5", true, false),
            Ok(())
        );
        assert_eq!(
            refuse_clear_text("the learner", "https://10.0.0.2:5", true, false),
            Ok(())
        );
        let e = refuse_clear_text("the coordinator", "10.0.0.2:5", false, false).unwrap_err();
        assert!(
            e.contains("the coordinator 10.0.0.2:5") && e.contains("--insecure"),
            "{e}"
        );
        // With a CA, any scheme but https is refused, in any case, even on loopback and even
        // when clear text is accepted.
        for insecure in [false, true] {
            for addr in ["http://127.0.0.1:5", "HTTP://10.0.0.2:5", "Http://h:1"] {
                let e = refuse_clear_text("the learner", addr, true, insecure).unwrap_err();
                assert!(e.contains("://") && e.contains("--ca"), "{addr}: {e}");
            }
        }
        assert_eq!(
            refuse_clear_text("the learner", "HTTPS://10.0.0.2:5", true, false),
            Ok(())
        );
    }
}
