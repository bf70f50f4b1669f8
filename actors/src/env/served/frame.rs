//! The local socket's framing (`env_server.protocol = "unix"`): the messages of
//! `psqd.v1.EnvServer`, each framed by its length, over a Unix stream socket. Pure logic.
//!
//! A request is `len: u32 LE | method: u8 | message`, `len` counting the method byte and the
//! message: method 1 is GetSpec, 2 Reset, 3 Step, and the message is the call's request,
//! protobuf-encoded. The reply is `len: u32 LE | status: u8 | payload`: status 0 and the reply
//! message, or a gRPC status code (3 INVALID_ARGUMENT: refused, nothing changed; any other: the
//! server failed) and a UTF-8 text saying why. Calls are answered one at a time, in order.

/// The calls, by their method byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Method {
    GetSpec = 1,
    Reset = 2,
    Step = 3,
}

/// Status byte of an answer.
pub const OK: u8 = 0;
/// Status byte of a refused call (gRPC's INVALID_ARGUMENT).
pub const REFUSED: u8 = 3;
/// Largest frame either side accepts, as for the gRPC channel's messages.
pub const MAX_FRAME: usize = 64 << 20;
/// Bytes before a frame's message: the length and the method or status byte.
pub const HEADER: usize = 5;

/// Starts a frame in `buf` (cleared) whose first byte is `kind`: a request's [`Method`], or an
/// answer's status. The message is appended after it and [`finish`] writes the length.
pub fn begin(buf: &mut Vec<u8>, kind: u8) {
    buf.clear();
    buf.extend_from_slice(&[0; 4]);
    buf.push(kind);
}

/// Writes the length of the frame in `buf`; `Err` if it is over [`MAX_FRAME`].
pub fn finish(buf: &mut [u8]) -> Result<(), String> {
    let len = buf.len() - 4;
    if len > MAX_FRAME {
        return Err(format!("a frame of {len} bytes is over {MAX_FRAME}"));
    }
    buf[..4].copy_from_slice(&(len as u32).to_le_bytes());
    Ok(())
}

/// The length a frame's first four bytes give (the status or method byte and the message),
/// checked against [`MAX_FRAME`].
pub fn length(header: [u8; 4]) -> Result<usize, String> {
    let len = u32::from_le_bytes(header) as usize;
    if len == 0 || len > MAX_FRAME {
        return Err(format!(
            "a frame of {len} bytes (at least 1 and at most {MAX_FRAME} expected)"
        ));
    }
    Ok(len)
}

/// A `StepRequest` with `actions`, protobuf-encoded onto `buf`: field 1, packed floats, which
/// is how protobuf itself encodes it (the tests check it), without a message to build.
pub fn put_step_request(buf: &mut Vec<u8>, actions: &[f32]) {
    if actions.is_empty() {
        return;
    }
    buf.push(0x0A);
    prost::encoding::encode_varint(4 * actions.len() as u64, buf);
    for a in actions {
        buf.extend_from_slice(&a.to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message as _;
    use psqd_proto::v1 as pb;

    #[test]
    fn a_step_request_is_encoded_as_protobuf_encodes_it() {
        for actions in [
            vec![],
            vec![0.5],
            vec![-1.0, 0.25, f32::MIN_POSITIVE, 1.0e30],
        ] {
            let mut buf = Vec::new();
            put_step_request(&mut buf, &actions);
            let want = pb::StepRequest {
                actions: actions.clone(),
            }
            .encode_to_vec();
            assert_eq!(buf, want, "{actions:?}");
        }
        // 40 floats: a payload of 160 bytes takes a two-byte varint.
        let mut buf = Vec::new();
        put_step_request(&mut buf, &[1.0; 40]);
        assert_eq!(&buf[..3], &[0x0A, 0xA0, 0x01]);
        assert_eq!(
            pb::StepRequest::decode(&buf[..]).unwrap().actions,
            [1.0; 40]
        );
    }

    #[test]
    fn a_frame_carries_its_length_and_method() {
        let mut buf = Vec::new();
        begin(&mut buf, Method::Step as u8);
        put_step_request(&mut buf, &[2.0]);
        finish(&mut buf).unwrap();
        // 1 method byte + tag + varint + 4 float bytes.
        assert_eq!(&buf[..5], &[7, 0, 0, 0, 3]);
        assert_eq!(length(buf[..4].try_into().unwrap()), Ok(7));
        assert!(length([0; 4]).unwrap_err().contains("at least 1"));
        let over = ((MAX_FRAME + 1) as u32).to_le_bytes();
        assert!(length(over).unwrap_err().contains("at most"));
    }
}
