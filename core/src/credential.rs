//! Actors' credentials: what the coordinator gives an actor when it registers, and what that
//! actor shows on each heartbeat and on each stream to the learner. The actors' token lets
//! its holder join a run; the credential makes it one actor and no other.
//!
//! A credential reads `ACTOR.EPOCH.MAC`. MAC is HMAC-SHA256 over the run id, the actor id and
//! the epoch, under the run's control token, which the coordinator and the learner hold and
//! actors never do. So the learner checks a stream's credential on its own, without a call to
//! the coordinator, and nobody with only the actors' token can make one. Each registration gets
//! a new epoch, and a later epoch of an actor replaces the earlier ones.

use crate::secret::Secret;
use ring::hmac;

/// Who a valid credential names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Issued {
    pub actor_id: u32,
    /// Rises with each registration in a session: the highest one seen is the actor's current.
    pub epoch: u64,
}

/// Why a credential is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CredentialError {
    #[error("no actor credential (the coordinator gives one at registration)")]
    Missing,
    #[error("the actor credential is not ACTOR.EPOCH.MAC")]
    Malformed,
    #[error("the actor credential was not issued by this run's coordinator")]
    Forged,
}

/// Issues and checks the credentials of one run's session.
pub struct Credentials {
    key: hmac::Key,
    run_id: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials")
            .field("run_id", &self.run_id)
            .field("key", &"***")
            .finish()
    }
}

/// Bytes of the MAC (hex in the credential).
const MAC_BYTES: usize = 32;

impl Credentials {
    /// The credentials of run `run_id`, keyed by its control token.
    pub fn new(control_token: &Secret, run_id: &str) -> Self {
        Self {
            key: hmac::Key::new(hmac::HMAC_SHA256, control_token.expose().as_bytes()),
            run_id: run_id.to_owned(),
        }
    }

    /// What is signed: a domain tag, then the fields, each ended by a NUL (none of them can
    /// hold one: the run id is checked text, the numbers are decimal).
    fn message(&self, actor_id: u32, epoch: u64) -> String {
        format!(
            "psqd actor credential v1\0{}\0{actor_id}\0{epoch}\0",
            self.run_id
        )
    }

    /// The credential of `actor_id` at `epoch`.
    pub fn issue(&self, actor_id: u32, epoch: u64) -> Secret {
        let tag = hmac::sign(&self.key, self.message(actor_id, epoch).as_bytes());
        let hex: String = tag.as_ref().iter().map(|b| format!("{b:02x}")).collect();
        Secret::new(format!("{actor_id}.{epoch}.{hex}"))
    }

    /// Who `text` names, if this run's coordinator issued it (the MAC is compared in constant
    /// time).
    pub fn verify(&self, text: &str) -> Result<Issued, CredentialError> {
        if text.is_empty() {
            return Err(CredentialError::Missing);
        }
        let mut parts = text.splitn(3, '.');
        let (Some(actor), Some(epoch), Some(mac)) = (parts.next(), parts.next(), parts.next())
        else {
            return Err(CredentialError::Malformed);
        };
        // Decimal, without leading zeros: one text per credential.
        let number = |s: &str| {
            !s.is_empty()
                && s.bytes().all(|b| b.is_ascii_digit())
                && (s == "0" || !s.starts_with('0'))
        };
        if !number(actor) || !number(epoch) || mac.len() != 2 * MAC_BYTES {
            return Err(CredentialError::Malformed);
        }
        let actor_id: u32 = actor.parse().map_err(|_| CredentialError::Malformed)?;
        let epoch: u64 = epoch.parse().map_err(|_| CredentialError::Malformed)?;
        let hex = |d: u8| (d as char).to_digit(16).map(|v| v as u8);
        let mut tag = [0u8; MAC_BYTES];
        for (byte, pair) in tag.iter_mut().zip(mac.as_bytes().chunks_exact(2)) {
            *byte = match (hex(pair[0]), hex(pair[1])) {
                (Some(hi), Some(lo)) => hi << 4 | lo,
                _ => return Err(CredentialError::Malformed),
            };
        }
        hmac::verify(&self.key, self.message(actor_id, epoch).as_bytes(), &tag)
            .map_err(|_| CredentialError::Forged)?;
        Ok(Issued { actor_id, epoch })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn run(token: &str, run_id: &str) -> Credentials {
        Credentials::new(&Secret::new(token), run_id)
    }

    #[test]
    fn an_issued_credential_names_its_actor_and_epoch() {
        let c = run("control", "run-1");
        let cred = c.issue(3, 17);
        assert!(cred.expose().starts_with("3.17."), "{}", cred.expose());
        assert_eq!(
            c.verify(cred.expose()),
            Ok(Issued {
                actor_id: 3,
                epoch: 17
            })
        );
    }

    #[test]
    fn the_mac_is_hmac_sha256_of_the_fields() {
        // RFC 4231 test case 2 pins ring's HMAC-SHA256 (key "Jefe"); our message is then
        // just that function of the tagged fields.
        let key = hmac::Key::new(hmac::HMAC_SHA256, b"Jefe");
        let tag = hmac::sign(&key, b"what do ya want for nothing?");
        let hex: String = tag.as_ref().iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(
            hex,
            "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
        let c = run("Jefe", "r");
        let mac = hmac::sign(&key, b"psqd actor credential v1\0r\x000\x005\0");
        let mac: String = mac.as_ref().iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(c.issue(0, 5).expose(), format!("0.5.{mac}"));
    }

    #[test]
    fn another_run_or_token_or_a_changed_field_is_refused() {
        let c = run("control", "run-1");
        let cred = c.issue(0, 1);
        let text = cred.expose();
        assert_eq!(
            run("control", "run-2").verify(text),
            Err(CredentialError::Forged)
        );
        assert_eq!(
            run("actor-token", "run-1").verify(text),
            Err(CredentialError::Forged)
        );
        let as_other_actor = format!("1{}", &text[1..]);
        assert_eq!(c.verify(&as_other_actor), Err(CredentialError::Forged));
        let later = text.replacen("0.1.", "0.2.", 1);
        assert_eq!(c.verify(&later), Err(CredentialError::Forged));
    }

    #[test]
    fn malformed_credentials_are_told_apart_from_forged_ones() {
        let c = run("control", "run-1");
        assert_eq!(c.verify(""), Err(CredentialError::Missing));
        for bad in [
            "0",
            "0.1",
            "a.1.00",
            "0.1.zz",
            &format!("00.1.{}", "0".repeat(64)),
            "-1.1.00",
            "99999999999.1.00",
            &format!("0.1.{}", "0".repeat(63)),
            &format!("0.1.{}", "g".repeat(64)),
            &format!("+0.1.{}", "0".repeat(64)),
            // 64 bytes, not 64 hex digits: refused, never cut inside a character.
            &format!("0.1.{}a", "€".repeat(21)),
        ] {
            assert_eq!(c.verify(bad), Err(CredentialError::Malformed), "{bad:?}");
        }
        assert_eq!(
            c.verify(&format!("0.1.{}", "0".repeat(64))),
            Err(CredentialError::Forged)
        );
    }

    #[test]
    fn its_debug_shows_no_key() {
        let shown = format!("{:?}", run("control-token-text", "run-1"));
        assert!(!shown.contains("control-token-text"), "{shown}");
    }

    proptest! {
        #[test]
        fn every_issued_credential_verifies_and_no_flipped_one_does(
            actor in any::<u32>(),
            epoch in any::<u64>(),
            at in 0usize..200,
        ) {
            let c = run("control", "run-1");
            let cred = c.issue(actor, epoch);
            prop_assert_eq!(c.verify(cred.expose()), Ok(Issued { actor_id: actor, epoch }));
            let mut bytes = cred.expose().as_bytes().to_vec();
            let at = at % bytes.len();
            bytes[at] = if bytes[at] == b'1' { b'2' } else { b'1' };
            let flipped = String::from_utf8(bytes).unwrap();
            prop_assert!(c.verify(&flipped).is_err(), "{}", flipped);
        }
    }
}
