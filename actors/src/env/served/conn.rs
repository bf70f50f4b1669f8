//! One connection to an env server, over gRPC or over the local socket ([`super::frame`]):
//! the three calls, each with a deadline, sorted into refused and lost as the client needs.

use super::frame::{self, Method};
use prost::Message;
use psqd_proto::v1::env_server_client::EnvServerClient;
use psqd_proto::v1::{self as pb};
use psqd_run::config::EnvProtocol;
use std::io::{ErrorKind, Read, Write};
use std::os::unix::net::UnixStream;
use std::time::{Duration, Instant};
use tonic::transport::{Channel, Endpoint};

/// One failed call, sorted: the server refused what we asked (our mistake, or a bad start),
/// or the server is lost (dead, hung, or failing inside).
#[derive(Debug)]
pub enum CallError {
    Refused(String),
    Lost(String),
}

/// A connection to an env server.
pub enum Conn {
    Grpc(Box<GrpcConn>),
    Unix(UnixConn),
}

/// gRPC: a tonic client and the runtime its calls block on.
pub struct GrpcConn {
    rt: tokio::runtime::Runtime,
    client: EnvServerClient<Channel>,
}

impl std::fmt::Debug for Conn {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Conn::Grpc(_) => "Conn::Grpc",
            Conn::Unix(_) => "Conn::Unix",
        })
    }
}

impl Conn {
    /// Connects to the server at `addr` (`HOST:PORT` for gRPC, the socket's path for `unix`),
    /// giving up after `timeout`.
    pub fn connect(protocol: EnvProtocol, addr: &str, timeout: Duration) -> Result<Self, String> {
        match protocol {
            EnvProtocol::Grpc => {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .map_err(|e| format!("cannot start an async runtime: {e}"))?;
                let endpoint = Endpoint::from_shared(format!("http://{addr}"))
                    .map_err(|e| format!("{addr:?} is not an address: {e}"))?
                    .connect_timeout(timeout)
                    .tcp_nodelay(true);
                let channel = rt.block_on(endpoint.connect()).map_err(|e| e.to_string())?;
                let client = EnvServerClient::new(channel)
                    .max_decoding_message_size(frame::MAX_FRAME)
                    .max_encoding_message_size(frame::MAX_FRAME);
                Ok(Conn::Grpc(Box::new(GrpcConn { rt, client })))
            }
            EnvProtocol::Unix => Ok(Conn::Unix(UnixConn::connect(addr, timeout)?)),
        }
    }

    /// GetSpec.
    pub fn get_spec(&mut self, timeout: Duration) -> Result<pb::EnvSpecReply, CallError> {
        match self {
            Conn::Grpc(g) => grpc(&g.rt, timeout, g.client.get_spec(pb::GetSpecRequest {})),
            Conn::Unix(c) => {
                let reply = c.call(Method::GetSpec, |_| {}, timeout)?;
                decode(reply)
            }
        }
    }

    /// Reset.
    pub fn reset(
        &mut self,
        request: pb::ResetRequest,
        timeout: Duration,
    ) -> Result<pb::ResetReply, CallError> {
        match self {
            Conn::Grpc(g) => grpc(&g.rt, timeout, g.client.reset(request)),
            Conn::Unix(c) => {
                let reply = c.call(Method::Reset, |b| request.encode_raw(b), timeout)?;
                decode(reply)
            }
        }
    }

    /// Step with `actions`; the answer goes into `reply` (its buffers reused).
    pub fn step(
        &mut self,
        actions: &[f32],
        timeout: Duration,
        reply: &mut pb::StepReply,
    ) -> Result<(), CallError> {
        match self {
            Conn::Grpc(g) => {
                let request = pb::StepRequest {
                    actions: actions.to_vec(),
                };
                *reply = grpc(&g.rt, timeout, g.client.step(request))?;
                Ok(())
            }
            Conn::Unix(c) => {
                let bytes = c.call(
                    Method::Step,
                    |b| frame::put_step_request(b, actions),
                    timeout,
                )?;
                reply.clear();
                reply
                    .merge(bytes)
                    .map_err(|e| CallError::Lost(format!("an undecodable StepReply: {e}")))
            }
        }
    }
}

fn grpc<T>(
    rt: &tokio::runtime::Runtime,
    timeout: Duration,
    call: impl Future<Output = Result<tonic::Response<T>, tonic::Status>>,
) -> Result<T, CallError> {
    match rt.block_on(async { tokio::time::timeout(timeout, call).await }) {
        Ok(Ok(r)) => Ok(r.into_inner()),
        Ok(Err(s)) if s.code() == tonic::Code::InvalidArgument => {
            Err(CallError::Refused(s.message().to_owned()))
        }
        Ok(Err(s)) => Err(CallError::Lost(format!("{:?}: {}", s.code(), s.message()))),
        Err(_) => Err(hung(timeout)),
    }
}

fn hung(timeout: Duration) -> CallError {
    CallError::Lost(format!(
        "no answer within env_server.timeout_ms = {} ms (hung)",
        timeout.as_millis()
    ))
}

fn decode<M: Message + Default>(bytes: &[u8]) -> Result<M, CallError> {
    M::decode(bytes).map_err(|e| {
        CallError::Lost(format!(
            "an undecodable {}: {e}",
            std::any::type_name::<M>()
                .rsplit("::")
                .next()
                .unwrap_or("reply")
        ))
    })
}

/// The local socket: one stream, and one buffer for every frame either way.
pub struct UnixConn {
    stream: UnixStream,
    buf: Vec<u8>,
}

impl UnixConn {
    /// Connects within `timeout`: a blocking connect to a socket whose backlog is full waits
    /// without end, so it runs in a thread of its own, left to end by itself if it is late.
    fn connect(path: &str, timeout: Duration) -> Result<Self, String> {
        let (tx, rx) = std::sync::mpsc::channel();
        let target = path.to_owned();
        std::thread::Builder::new()
            .name("env-socket-connect".into())
            .spawn(move || {
                let _ = tx.send(UnixStream::connect(&target));
            })
            .map_err(|e| format!("{path}: cannot start a thread to connect: {e}"))?;
        let stream = match rx.recv_timeout(timeout) {
            Ok(r) => r.map_err(|e| format!("{path}: {e}"))?,
            Err(_) => {
                return Err(format!(
                    "{path}: no connection within {} ms (the server's backlog is full, or it \
                     hangs)",
                    timeout.as_millis()
                ));
            }
        };
        Ok(Self {
            stream,
            buf: Vec::with_capacity(4096),
        })
    }

    /// Shuts the stream down both ways, as a server that goes away does (tests).
    #[cfg(test)]
    pub fn shutdown(&self) {
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }

    /// Sends one request of `method` (its message written by `put`) and returns the answer's
    /// message, all within `timeout`.
    fn call(
        &mut self,
        method: Method,
        put: impl FnOnce(&mut Vec<u8>),
        timeout: Duration,
    ) -> Result<&[u8], CallError> {
        let deadline = Instant::now() + timeout;
        frame::begin(&mut self.buf, method as u8);
        put(&mut self.buf);
        frame::finish(&mut self.buf).map_err(CallError::Refused)?;
        write_full(&mut self.stream, &self.buf, deadline, timeout)?;
        let mut header = [0u8; 4];
        read_full(&mut self.stream, &mut header, deadline, timeout)?;
        let len = frame::length(header).map_err(CallError::Lost)?;
        self.buf.resize(len, 0);
        read_full(&mut self.stream, &mut self.buf, deadline, timeout)?;
        match self.buf[0] {
            frame::OK => Ok(&self.buf[1..]),
            status => {
                let text = String::from_utf8_lossy(&self.buf[1..]).into_owned();
                Err(if status == frame::REFUSED {
                    CallError::Refused(text)
                } else {
                    CallError::Lost(format!("status {status}: {text}"))
                })
            }
        }
    }
}

/// Writes all of `buf` to `stream` by `deadline`.
fn write_full(
    stream: &mut UnixStream,
    buf: &[u8],
    deadline: Instant,
    timeout: Duration,
) -> Result<(), CallError> {
    by_deadline(buf.len(), deadline, timeout, "sending on", |at, left| {
        stream.set_write_timeout(Some(left))?;
        stream.write(&buf[at..])
    })
}

/// Fills `buf` from `stream` by `deadline`.
fn read_full(
    stream: &mut UnixStream,
    buf: &mut [u8],
    deadline: Instant,
    timeout: Duration,
) -> Result<(), CallError> {
    by_deadline(buf.len(), deadline, timeout, "reading", |at, left| {
        stream.set_read_timeout(Some(left))?;
        stream.read(&mut buf[at..])
    })
}

/// Moves `len` bytes by `deadline` with `io(done, time left)`, one read or write a call: 0
/// bytes moved is a closed connection, and no time left a hung server.
fn by_deadline(
    len: usize,
    deadline: Instant,
    timeout: Duration,
    doing: &str,
    mut io: impl FnMut(usize, Duration) -> std::io::Result<usize>,
) -> Result<(), CallError> {
    let mut done = 0;
    while done < len {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(hung(timeout));
        }
        match io(done, left) {
            Ok(0) => return Err(CallError::Lost("the server closed the connection".into())),
            Ok(n) => done += n,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(io_lost(e, timeout, doing)),
        }
    }
    Ok(())
}

fn io_lost(e: std::io::Error, timeout: Duration, doing: &str) -> CallError {
    match e.kind() {
        ErrorKind::WouldBlock | ErrorKind::TimedOut => hung(timeout),
        _ => CallError::Lost(format!("{doing} the socket: {e}")),
    }
}
