"""The local socket: `psqd.v1.EnvServer`'s calls over a Unix stream socket, each message framed
by its length (psqd's `env_server.protocol = "unix"`). No HTTP/2 stack on either side, so a call
costs a few system calls instead of grpcio's tens of microseconds.

A request is `len: u32 LE | method: u8 | message`, `len` counting the method byte and the
message; method 1 is GetSpec, 2 Reset, 3 Step, and the message is the call's request,
protobuf-encoded. The answer is `len: u32 LE | status: u8 | payload`: status 0 and the reply
message, or a gRPC status code and a UTF-8 text (3 INVALID_ARGUMENT: refused, nothing changed;
13 INTERNAL: the server failed; 12 UNIMPLEMENTED: an unknown method). Each connection's calls are
answered in order; calls of several connections one at a time.
"""

import os
import socket
import threading

METHODS = {1: "GetSpec", 2: "Reset", 3: "Step"}
OK, REFUSED, UNIMPLEMENTED, INTERNAL = 0, 3, 12, 13
MAX_FRAME = 64 << 20


def frame(status, payload):
    """One answer (or request: the method in place of the status) as bytes."""
    return (len(payload) + 1).to_bytes(4, "little") + bytes((status,)) + payload


class UnixServer:
    """Serves `answer(method_name, message_bytes) -> (status, payload)` on a Unix socket at
    `path`, one thread per connection. `stop()` closes the socket and every connection."""

    def __init__(self, path, answer):
        if os.path.exists(path):
            raise FileExistsError(f"{path} exists: a socket of another server, or a stale one to remove")
        self.path = path
        self.answer = answer
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(path)
        self.sock.listen(8)
        self.conns = []
        self.lock = threading.Lock()
        self.closed = False
        self.thread = threading.Thread(target=self._accept, name="unix-accept", daemon=True)

    def start(self):
        self.thread.start()
        return self

    def _accept(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return  # closed by stop()
            with self.lock:
                if self.closed:
                    conn.close()
                    return
                self.conns.append(conn)
            threading.Thread(target=self._serve, args=(conn,), name="unix-conn", daemon=True).start()

    def _serve(self, conn):
        buf = bytearray(1 << 16)
        view = memoryview(buf)
        have = 0
        try:
            while True:
                while have < 4:
                    k = conn.recv_into(view[have:])
                    if k == 0:
                        return
                    have += k
                n = int.from_bytes(buf[:4], "little")
                if n == 0 or n > MAX_FRAME:
                    conn.sendall(frame(INTERNAL, f"a frame of {n} bytes (at least 1 and at most {MAX_FRAME} expected)".encode()))
                    return
                total = 4 + n
                if total > len(buf):
                    view.release()
                    buf.extend(bytes(total - len(buf)))
                    view = memoryview(buf)
                while have < total:
                    k = conn.recv_into(view[have:])
                    if k == 0:
                        return
                    have += k
                code = buf[4]
                method = METHODS.get(code)
                message = bytes(view[5:total])
                if have > total:  # the client sent ahead: keep the rest for the next call
                    buf[: have - total] = buf[total:have]
                have -= total
                if method is None:
                    status, payload = UNIMPLEMENTED, f"unknown method {code}".encode()
                else:
                    status, payload = self.answer(method, message)
                conn.sendall(frame(status, payload))
        except OSError:
            return  # the client went away, or stop() closed the connection
        finally:
            with self.lock:
                if conn in self.conns:
                    self.conns.remove(conn)
            conn.close()

    def stop(self, grace=None):
        """Stops serving; returns an object with `wait()`, as a grpc server's `stop` does."""
        with self.lock:
            self.closed = True
            conns, self.conns = self.conns, []
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        try:
            os.unlink(self.path)
        except OSError:
            pass
        event = threading.Event()
        event.set()
        return event
