//! Which connections a psqd gRPC server holds: at most [`MAX_CONNECTIONS`] in all, at most a
//! number per peer address, and (where the server asks for it) only those that make a call
//! the server authenticates within a deadline. A connection beyond a limit is closed as soon
//! as it is accepted, and one that stays anonymous past its deadline is closed then, so no
//! client can hold the server's descriptors, memory or connection slots by opening
//! connections and sending nothing.

use std::collections::HashMap;
use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

/// Connections a psqd gRPC server holds at once at the least; one more is closed as soon as
/// it is accepted. A run of more actors gets more ([`Admission::for_actors`]).
pub const MAX_CONNECTIONS: usize = 256;
/// Connections one peer address holds at once at the least, on the same terms. Peers on
/// loopback (the run's own host) are not limited per address.
pub const MAX_CONNECTIONS_PER_PEER: usize = 64;
/// Connections each actor of a run may hold on one server: its transitions and its weights,
/// each on a connection of its own.
const CONNECTIONS_PER_ACTOR: usize = 2;
/// What a run's server keeps beyond one address's share, for every other peer.
const CONNECTIONS_FOR_OTHERS: usize = 192;

/// The connections of one server that have made an authenticated call, by peer address: the
/// server's handlers mark them ([`Authenticated::mark`]); the connection's deadline reads it.
#[derive(Debug, Clone, Default)]
pub struct Authenticated(Arc<Mutex<HashMap<SocketAddr, Arc<AtomicBool>>>>);

impl Authenticated {
    /// The connection from `peer` made a call the server authenticated (`None`: a connection
    /// without an address, which no deadline watches).
    pub fn mark(&self, peer: Option<SocketAddr>) {
        if let Some(peer) = peer
            && let Some(flag) = self.lock().get(&peer)
        {
            flag.store(true, Ordering::Release);
        }
    }

    fn watch(&self, peer: SocketAddr) -> Arc<AtomicBool> {
        let flag = Arc::new(AtomicBool::new(false));
        self.lock().insert(peer, Arc::clone(&flag));
        flag
    }

    fn forget(&self, peer: SocketAddr) {
        self.lock().remove(&peer);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<SocketAddr, Arc<AtomicBool>>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The limits one server admits connections under.
#[derive(Debug, Clone)]
pub struct Admission {
    pub max: usize,
    pub per_peer: usize,
    /// Loopback peers are not held to `per_peer` (the run's own host, where every process
    /// has one address).
    pub loopback_unlimited: bool,
    /// A connection must make an authenticated call within this (`None`: no deadline, for a
    /// server whose calls need no token, like the coordinator's status API).
    pub deadline: Option<Duration>,
    pub authenticated: Authenticated,
}

impl Admission {
    /// At most `max` connections, [`MAX_CONNECTIONS_PER_PEER`] per peer, no deadline.
    pub fn new(max: usize) -> Self {
        Self {
            max,
            per_peer: MAX_CONNECTIONS_PER_PEER,
            loopback_unlimited: true,
            deadline: None,
            authenticated: Authenticated::default(),
        }
    }

    /// The limits of a server of a run of `max_actors` (`limits.max_actors`): one address may
    /// carry all of the run's actors (one host, or all of them behind one NAT), and the server
    /// keeps [`CONNECTIONS_FOR_OTHERS`] more for everyone else. For the default 16 actors that
    /// is 64 per address and 256 in all.
    pub fn for_actors(max_actors: usize) -> Self {
        let per_peer = MAX_CONNECTIONS_PER_PEER.max(CONNECTIONS_PER_ACTOR * max_actors + 8);
        Self {
            per_peer,
            ..Self::new(MAX_CONNECTIONS.max(per_peer + CONNECTIONS_FOR_OTHERS))
        }
    }

    /// The same, closing a connection that has made no authenticated call after `deadline`.
    pub fn with_deadline(mut self, deadline: Duration) -> Self {
        self.deadline = Some(deadline);
        self
    }
}

/// Where a connection comes from.
pub trait PeerAddr {
    fn peer(&self) -> Option<SocketAddr>;
}

impl PeerAddr for tokio::net::TcpStream {
    fn peer(&self) -> Option<SocketAddr> {
        self.peer_addr().ok()
    }
}

/// The connections each peer address holds now.
type PeerCounts = Arc<Mutex<HashMap<IpAddr, usize>>>;

/// What a connection that must authenticate waits on.
struct Deadline {
    authenticated: Arc<AtomicBool>,
    at: Pin<Box<tokio::time::Sleep>>,
}

/// A connection that holds one of its server's connection slots (and one of its peer's) until
/// it closes.
pub struct Limited<IO> {
    io: IO,
    _slot: tokio::sync::OwnedSemaphorePermit,
    peer: Option<(SocketAddr, PeerCounts, Authenticated)>,
    /// Whether it counts against its address's share (loopback does not).
    counted: bool,
    deadline: Option<Deadline>,
}

impl<IO> std::fmt::Debug for Limited<IO> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Limited")
            .field("peer", &self.peer.as_ref().map(|p| p.0))
            .field("authenticating", &self.deadline.is_some())
            .finish_non_exhaustive()
    }
}

impl<IO> Drop for Limited<IO> {
    fn drop(&mut self) {
        if let Some((addr, counts, authenticated)) = &self.peer {
            if self.counted {
                let mut counts = counts.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(n) = counts.get_mut(&addr.ip()) {
                    *n -= 1;
                    if *n == 0 {
                        counts.remove(&addr.ip());
                    }
                }
            }
            authenticated.forget(*addr);
        }
    }
}

impl<IO: tonic::transport::server::Connected> tonic::transport::server::Connected for Limited<IO> {
    type ConnectInfo = IO::ConnectInfo;
    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

impl<IO: tokio::io::AsyncRead + Unpin> tokio::io::AsyncRead for Limited<IO> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        // The server always waits to read its connections, so the deadline's timer is
        // registered here, and fires here.
        if let Some(d) = &mut self.deadline {
            if d.authenticated.load(Ordering::Acquire) {
                self.deadline = None;
            } else if d.at.as_mut().poll(cx).is_ready() {
                return Poll::Ready(Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "no authenticated call within the deadline",
                )));
            }
        }
        Pin::new(&mut self.io).poll_read(cx, buf)
    }
}

impl<IO: tokio::io::AsyncWrite + Unpin> tokio::io::AsyncWrite for Limited<IO> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

/// Why a connection was closed at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Refused {
    Full,
    PeerFull,
}

/// `incoming` under `admission`'s limits: a connection beyond them is closed at once (and
/// logged, one line per reason per interval).
pub fn admit<IO, E>(
    incoming: impl tokio_stream::Stream<Item = Result<IO, E>> + Send + 'static,
    admission: Admission,
) -> impl tokio_stream::Stream<Item = Result<Limited<IO>, E>> + Send + 'static
where
    IO: PeerAddr + Send + 'static,
    E: Send + 'static,
{
    use tokio_stream::StreamExt;
    let slots = Arc::new(tokio::sync::Semaphore::new(admission.max));
    let counts: PeerCounts = Arc::default();
    let log = Mutex::new(crate::log_limit::LogLimit::new(crate::log_limit::INTERVAL));
    let refuse = move |why: Refused| {
        let admitted = log
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .admit(why, std::time::Instant::now());
        if let Some(left_out) = admitted {
            tracing::warn!(
                max = admission.max,
                per_peer = admission.per_peer,
                ?why,
                left_out,
                "a connection beyond the limit was closed (left_out: others since the last line)"
            );
        }
        None
    };
    incoming.filter_map(move |conn| {
        let io = match conn {
            Err(e) => return Some(Err(e)),
            Ok(io) => io,
        };
        let Ok(slot) = Arc::clone(&slots).try_acquire_owned() else {
            return refuse(Refused::Full);
        };
        let addr = io.peer();
        // The run's own host (its actors, probes, the operator) is not held to one address's
        // share: there every process has the same address.
        let counted = addr.is_some_and(|a| !(admission.loopback_unlimited && a.ip().is_loopback()));
        if let Some(addr) = addr.filter(|_| counted) {
            let mut c = counts.lock().unwrap_or_else(|p| p.into_inner());
            let n = c.entry(addr.ip()).or_insert(0);
            if *n >= admission.per_peer {
                drop(c);
                return refuse(Refused::PeerFull);
            }
            *n += 1;
        }
        let deadline = match (admission.deadline, addr) {
            (Some(after), Some(addr)) => Some(Deadline {
                authenticated: admission.authenticated.watch(addr),
                at: Box::pin(tokio::time::sleep(after)),
            }),
            _ => None,
        };
        Some(Ok(Limited {
            io,
            _slot: slot,
            peer: addr.map(|a| (a, Arc::clone(&counts), admission.authenticated.clone())),
            counted,
            deadline,
        }))
    })
}

/// `incoming` with at most `max` connections open at once, and at most
/// [`MAX_CONNECTIONS_PER_PEER`] from one address; a connection beyond them is closed at once.
pub fn limit_connections<IO, E>(
    incoming: impl tokio_stream::Stream<Item = Result<IO, E>> + Send + 'static,
    max: usize,
) -> impl tokio_stream::Stream<Item = Result<Limited<IO>, E>> + Send + 'static
where
    IO: PeerAddr + Send + 'static,
    E: Send + 'static,
{
    admit(incoming, Admission::new(max))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncReadExt;

    /// Serves `admission` on a fresh loopback port; what it admits arrives on the channel.
    async fn serve(
        admission: Admission,
    ) -> (
        SocketAddr,
        tokio::sync::mpsc::UnboundedReceiver<Limited<tokio::net::TcpStream>>,
    ) {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let mut incoming = Box::pin(admit(
            tokio_stream::wrappers::TcpListenerStream::new(listener),
            admission,
        ));
        let (tx, held) = tokio::sync::mpsc::unbounded_channel();
        tokio::spawn(async move {
            use tokio_stream::StreamExt;
            while let Some(Ok(conn)) = incoming.next().await {
                let _ = tx.send(conn);
            }
        });
        (addr, held)
    }

    /// Whether the server closed `c` within 2 s.
    async fn closed(mut c: tokio::net::TcpStream) -> bool {
        let mut buf = [0u8; 1];
        matches!(
            tokio::time::timeout(Duration::from_secs(2), c.read(&mut buf)).await,
            Ok(Ok(0)) | Ok(Err(_))
        )
    }

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    /// Beyond the limit a connection is closed at once; one closing frees its slot.
    #[test]
    fn connections_beyond_the_limit_are_closed_and_a_closed_one_frees_its_slot() {
        rt().block_on(async {
            let (addr, mut held) = serve(Admission::new(2)).await;
            let connect = || tokio::net::TcpStream::connect(addr);
            let (a, b) = (connect().await.unwrap(), connect().await.unwrap());
            let first = held.recv().await.unwrap();
            let _second = held.recv().await.unwrap();
            assert!(closed(connect().await.unwrap()).await, "a third was served");
            drop(first);
            drop(a);
            tokio::time::sleep(Duration::from_millis(50)).await;
            let d = connect().await.unwrap();
            let _fourth = tokio::time::timeout(Duration::from_secs(2), held.recv())
                .await
                .expect("a freed slot takes a new connection")
                .unwrap();
            assert!(
                !closed(d).await,
                "the connection in the freed slot was closed"
            );
            drop(b);
        });
    }

    /// One address holds at most `per_peer` connections, however many the server has left;
    /// another address is served meanwhile, and a closed one gives its peer a slot back.
    #[test]
    fn one_peer_holds_at_most_its_share() {
        rt().block_on(async {
            let (addr, mut held) = serve(Admission {
                per_peer: 2,
                loopback_unlimited: false,
                ..Admission::new(10)
            })
            .await;
            let from = |ip: [u8; 4]| async move {
                let s = tokio::net::TcpSocket::new_v4().unwrap();
                s.bind(SocketAddr::from((ip, 0))).unwrap();
                s.connect(addr).await.unwrap()
            };
            let (_a, _b) = (from([127, 0, 0, 1]).await, from([127, 0, 0, 1]).await);
            let first = held.recv().await.unwrap();
            let _second = held.recv().await.unwrap();
            assert!(
                closed(from([127, 0, 0, 1]).await).await,
                "a third from one peer"
            );
            let other = from([127, 0, 0, 3]).await;
            let _third = held.recv().await.unwrap();
            assert!(!closed(other).await, "another peer was refused");
            drop(first);
            tokio::time::sleep(Duration::from_millis(50)).await;
            let again = from([127, 0, 0, 1]).await;
            let _back = tokio::time::timeout(Duration::from_secs(2), held.recv())
                .await
                .expect("the peer's freed slot takes a connection")
                .unwrap();
            assert!(!closed(again).await);
        });
    }

    /// By default loopback is not held to one address's share, only to the total.
    #[test]
    fn loopback_peers_are_not_limited_per_address_but_by_the_total() {
        rt().block_on(async {
            let (addr, mut held) = serve(Admission {
                per_peer: 2,
                ..Admission::new(4)
            })
            .await;
            let (mut clients, mut admitted) = (Vec::new(), Vec::new());
            for _ in 0..4 {
                clients.push(tokio::net::TcpStream::connect(addr).await.unwrap());
                admitted.push(held.recv().await.unwrap());
            }
            let c = tokio::net::TcpStream::connect(addr).await.unwrap();
            assert!(closed(c).await, "the total still holds");
        });
    }

    #[test]
    fn a_run_of_more_actors_gets_room_for_all_of_them_on_one_address() {
        let default = Admission::for_actors(16);
        assert_eq!((default.per_peer, default.max), (64, 256));
        let many = Admission::for_actors(130);
        assert_eq!(many.per_peer, 2 * 130 + 8);
        assert_eq!(many.max, 2 * 130 + 8 + 192);
    }

    /// A connection that makes no authenticated call is closed at its deadline; one that does
    /// stays open past it.
    #[test]
    fn an_anonymous_connection_is_closed_at_its_deadline() {
        rt().block_on(async {
            let admission = Admission::new(10).with_deadline(Duration::from_millis(300));
            let authenticated = admission.authenticated.clone();
            let (addr, mut held) = serve(admission).await;
            // The server side reads each admitted connection, as a server would.
            let (tx, mut ends) = tokio::sync::mpsc::unbounded_channel();
            let anonymous = tokio::net::TcpStream::connect(addr).await.unwrap();
            let known = tokio::net::TcpStream::connect(addr).await.unwrap();
            for _ in 0..2 {
                let mut conn = held.recv().await.unwrap();
                let peer = conn.peer.as_ref().unwrap().0;
                if peer == known.local_addr().unwrap() {
                    authenticated.mark(Some(peer));
                }
                let tx = tx.clone();
                tokio::spawn(async move {
                    let mut buf = [0u8; 1];
                    let read = conn.read(&mut buf).await;
                    let _ = tx.send((peer, read.map_err(|e| e.kind())));
                });
            }
            let (peer, read) = tokio::time::timeout(Duration::from_secs(2), ends.recv())
                .await
                .expect("the anonymous connection was closed")
                .unwrap();
            assert_eq!(peer, anonymous.local_addr().unwrap());
            assert_eq!(read, Err(std::io::ErrorKind::TimedOut));
            assert!(
                tokio::time::timeout(Duration::from_millis(500), ends.recv())
                    .await
                    .is_err(),
                "the authenticated connection was closed too"
            );
            drop(known);
        });
    }
}
