//! The `psqd.v1` gRPC package (files under `proto/psqd/v1/`), generated at build time with
//! protox, so no system `protoc` is needed.
//!
//! - [`v1`]: messages and the `Learner` / `Coordinator` clients and servers.
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors, for server reflection.

/// Messages and services of the `psqd.v1` package.
#[allow(missing_debug_implementations, clippy::all)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/psqd.v1.rs"));
}

/// Encoded `google.protobuf.FileDescriptorSet` of every `psqd.v1` file, for reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/psqd_v1_descriptor.bin"));

/// The gRPC name of the learner service (`psqd.v1.Learner`), for health checks.
pub const LEARNER_SERVICE: &str = "psqd.v1.Learner";
/// The gRPC name of the coordinator service (`psqd.v1.Coordinator`), for health checks.
pub const COORDINATOR_SERVICE: &str = "psqd.v1.Coordinator";
/// The gRPC name of the environment service (`psqd.v1.EnvServer`) that served envs implement.
pub const ENV_SERVICE: &str = "psqd.v1.EnvServer";
/// The gRPC name of the served policy (`psqd.v1.Policy`, `coordinator serve`), for health checks.
pub const POLICY_SERVICE: &str = "psqd.v1.Policy";

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn descriptor_set_names_every_service() {
        let fds = prost_types_free_decode(FILE_DESCRIPTOR_SET);
        for name in ["Learner", "Coordinator", "Policy"] {
            assert!(fds.contains(name), "descriptor set lacks service {name}");
        }
    }

    /// The descriptor set must decode as protobuf; we only look for the names in it.
    fn prost_types_free_decode(bytes: &[u8]) -> String {
        // A FileDescriptorSet is `repeated FileDescriptorProto file = 1`; decoding it as a
        // message with unknown fields skipped must succeed.
        #[derive(Clone, PartialEq, prost::Message)]
        struct Set {
            #[prost(bytes = "vec", repeated, tag = "1")]
            file: Vec<Vec<u8>>,
        }
        let set = Set::decode(bytes).expect("descriptor set decodes");
        assert_eq!(set.file.len(), 5, "five psqd.v1 files");
        set.file
            .iter()
            .map(|f| String::from_utf8_lossy(f).into_owned())
            .collect()
    }

    #[test]
    fn transition_batch_roundtrips() {
        let batch = v1::TransitionBatch {
            run_id: "r".into(),
            actor_id: 3,
            batch_seq: 9,
            layout: Some(v1::TransitionLayout {
                layout_version: 1,
                obs_dim: 2,
                action_dim: 2,
                n_subtasks: 3,
                record_bytes: 61,
            }),
            count: 1,
            records: vec![7u8; 61].into(),
            sink_id: 0x5eed,
            sink_seq: 4,
        };
        let decoded = v1::TransitionBatch::decode(batch.encode_to_vec().as_slice()).unwrap();
        assert_eq!(decoded, batch);
    }
}
