//! A trained policy served back: `coordinator serve` on a finished run answers `psqd.v1.Policy`
//! from the generated Rust client and from Python's grpcio through reflection alone, with the
//! final agent (the same actions as that agent in this process, seed for seed), refuses a bad
//! observation with INVALID_ARGUMENT and keeps serving, reports SERVING to health checks and
//! stops on SIGTERM. A run without a final agent and clear text beyond loopback are refused.

use crate::harness::*;
use psqd_analysis::serve::{Agent, Mode, load};
use psqd_proto::v1 as pb;
use psqd_proto::v1::policy_client::PolicyClient;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// A running `coordinator serve` and the address it printed.
struct Served {
    child: Child,
    addr: String,
}

impl Served {
    /// Starts `coordinator serve --run-dir DIR --listen 127.0.0.1:0 ARGS` and waits (30 s at
    /// most) for its line on stdout.
    fn start(dir: &Path, args: &[&str]) -> Self {
        let mut child = Command::new(bin("coordinator"))
            .arg("serve")
            .arg("--run-dir")
            .arg(dir)
            .args(["--listen", "127.0.0.1:0"])
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("coordinator serve starts");
        let stdout = child.stdout.take().expect("piped");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let line = match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(line) => line,
            Err(_) => {
                let _ = child.kill();
                let out = child.wait_with_output().expect("its output");
                panic!(
                    "coordinator serve printed no address: {}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
        };
        let want = format!("serving the policy of {} on ", dir.display());
        let addr = line
            .strip_prefix(&want)
            .unwrap_or_else(|| panic!("{line:?} is not {want:?}ADDR"))
            .to_owned();
        Self { child, addr }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn act(observation: &[f32], mode: pb::ActMode, seed: Option<u64>) -> pb::ActRequest {
    pb::ActRequest {
        observation: observation.to_vec(),
        mode: mode as i32,
        seed,
    }
}

/// States of the point-nav domain: the fixed starts' corners, beside the obstacle, in it.
const STATES: [[f32; 2]; 5] = [
    [-9.0, -9.0],
    [4.0, -9.0],
    [0.0, -3.0],
    [2.95, -3.6],
    [-2.0, 0.0],
];

/// Called by the shared-memory full-run test with its finished run directory.
pub fn the_trained_policy_is_served(dir: &Path, python: &str) {
    let served = Served::start(dir, &["--seed", "3"]);
    let addr = served.addr.clone();
    let final_weights =
        psqd_learner::checkpoint::read_weights(&checkpoint_of(dir, "adapt[3]").unwrap()).unwrap();
    // The final agent in this process, to compare the served answers with.
    let mut ours = Agent::new(&load(dir, None).unwrap().policy, 0).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut client = PolicyClient::connect(format!("http://{addr}"))
            .await
            .expect("the served policy takes connections");
        let info = client
            .get_policy_info(pb::GetPolicyInfoRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(info.env, "point-nav");
        assert_eq!(info.subtasks, ["obstacle", "top_reach", "side_reach"]);
        assert_eq!((info.obs_dim, info.action_dim, info.levels), (2, 2, 3));
        assert_eq!(info.epsilon.len(), 2);
        assert_eq!(info.phase, "adapt[3]");
        assert_eq!(info.weights_version, final_weights.version);
        assert_eq!(info.proposals, "grid");
        assert_eq!(info.run_dir, dir.display().to_string());
        let mut levels = std::collections::BTreeSet::new();
        for (i, s) in STATES.iter().enumerate() {
            for mode in [pb::ActMode::Sample, pb::ActMode::Greedy] {
                let seed = 100 + i as u64;
                let r = client
                    .act(act(s, mode, Some(seed)))
                    .await
                    .unwrap()
                    .into_inner();
                assert_eq!(r.action.len(), 2, "{r:?}");
                assert!(r.action.iter().all(|v| (-1.0..=1.0).contains(v)), "{r:?}");
                assert!((1..=3).contains(&r.level), "{r:?}");
                assert!(
                    r.allowed_fraction > 0.0 && r.allowed_fraction <= 1.0,
                    "{r:?}"
                );
                assert_eq!(r.candidates, 100, "the 10 × 10 grid");
                assert_eq!(r.weights_version, final_weights.version);
                levels.insert(r.level);
                let m = match mode {
                    pb::ActMode::Sample => Mode::Sample,
                    pb::ActMode::Greedy => Mode::Greedy,
                };
                let here = ours.act(s, m, Some(seed)).unwrap();
                assert_eq!(
                    r.action, here.action,
                    "{s:?} {mode:?}: the final agent's action"
                );
                assert_eq!(r.level as usize, here.level);
                assert_eq!(r.allowed_fraction, here.allowed_fraction);
            }
            // Without a seed the server's stream draws.
            let r = client.act(act(s, pb::ActMode::Sample, None)).await.unwrap();
            assert!(r.get_ref().action.iter().all(|v| v.abs() <= 1.0));
        }
        assert!(!levels.is_empty());
        // A bad observation is refused, and the server goes on serving.
        for (obs, says) in [
            (vec![1.0], "observation has 1 values, expected 2"),
            (vec![0.0, f32::NAN], "non-finite"),
            (vec![], "observation has 0 values"),
        ] {
            let e = client
                .act(act(&obs, pb::ActMode::Sample, None))
                .await
                .unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{obs:?}: {e:?}");
            assert!(e.message().contains(says), "{obs:?}: {e:?}");
        }
        let again = client
            .act(act(&STATES[0], pb::ActMode::Sample, Some(100)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            again.action,
            ours.act(&STATES[0], Mode::Sample, Some(100))
                .unwrap()
                .action
        );
    });
    // Health, as a probe asks it.
    let health = Command::new(bin("coordinator"))
        .args([
            "health",
            "--addr",
            &addr,
            "--service",
            psqd_proto::POLICY_SERVICE,
        ])
        .output()
        .unwrap();
    assert!(
        health.status.success() && String::from_utf8_lossy(&health.stdout).trim() == "SERVING",
        "{}{}",
        String::from_utf8_lossy(&health.stdout),
        String::from_utf8_lossy(&health.stderr)
    );
    // A stock client: Python grpcio, knowing only the address and the method's name.
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../bench/grpc_reflection_client.py"
    );
    let out = Command::new(python)
        .arg(script)
        .arg(&addr)
        .arg("psqd.v1.Policy/Act")
        .arg(r#"{"observation": [-9.0, -9.0], "mode": "ACT_MODE_GREEDY", "seed": "7"}"#)
        .output()
        .unwrap_or_else(|e| panic!("the stock-client check cannot run {python}: {e}"));
    assert!(
        out.status.success(),
        "stock client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reply: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let action: Vec<f32> = reply["action"]
        .as_array()
        .unwrap_or_else(|| panic!("no action in {reply}"))
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let here = ours.act(&STATES[0], Mode::Greedy, Some(7)).unwrap().action;
    assert!(
        action.len() == 2 && action.iter().zip(&here).all(|(a, b)| (a - b).abs() <= 1e-6),
        "{reply}: the final agent's action is {here:?}"
    );
    let level = reply["level"].as_u64().unwrap_or_else(|| panic!("{reply}"));
    assert!((1..=3).contains(&level), "{reply}");
    // SIGTERM stops it, soon and cleanly, though a client keeps a connection open (the Rust
    // client's, whose runtime no longer runs, and a bare TCP one).
    let _idle = std::net::TcpStream::connect(&addr).unwrap();
    let mut served = served;
    signal(served.child.id(), libc::SIGTERM);
    wait_until(
        "coordinator serve exits on SIGTERM",
        Duration::from_secs(10),
        || served.child.try_wait().unwrap().is_some(),
    );
    let status = served.child.wait().unwrap();
    assert!(status.success(), "{status:?}");
    // An earlier phase's agent: the zero-shot one, from pre-training's checkpoint.
    let zero_shot = Served::start(dir, &["--phase", "zero_shot_eval"]);
    rt.block_on(async {
        let mut client = PolicyClient::connect(format!("http://{}", zero_shot.addr))
            .await
            .unwrap();
        let info = client
            .get_policy_info(pb::GetPolicyInfoRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!((info.phase.as_str(), info.levels), ("pretrain", 3));
    });
}

/// A directory whose run has no final agent yet, a bad phase and clear text beyond loopback
/// are refused before anything is served, each naming what is wrong.
#[test]
fn serve_refuses_a_run_without_its_final_agent_and_clear_text_beyond_loopback() {
    let tmp = TempDir::new("serve-refused");
    let dir = tmp.0.join("run");
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = psqd_run::RunConfig::default_with(&[]).unwrap();
    std::fs::write(dir.join("config.toml"), cfg.to_toml()).unwrap();
    let refused = |args: &[&str]| {
        let out = Command::new(bin("coordinator"))
            .arg("serve")
            .arg("--run-dir")
            .arg(&dir)
            .args(args)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} was served");
        assert!(
            out.stdout.is_empty(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stdout)
        );
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = refused(&["--listen", "127.0.0.1:0"]);
    assert!(
        err.contains("no checkpoint of adapt[3]") && err.contains("not finished"),
        "{err}"
    );
    let err = refused(&["--listen", "127.0.0.1:0", "--phase", "adapt[7]"]);
    assert!(err.contains("--phase adapt[7]"), "{err}");
    let err = refused(&["--listen", "0.0.0.0:0"]);
    assert!(
        err.contains("0.0.0.0:0") && err.contains("--insecure"),
        "{err}"
    );
    let err = refused(&["--listen", "127.0.0.1:0", "--tls-cert", "c.pem"]);
    assert!(err.contains("--tls-key"), "{err}");
    let out = Command::new(bin("coordinator"))
        .args(["serve", "--run-dir"])
        .arg(tmp.0.join("nope"))
        .args(["--listen", "127.0.0.1:0"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("not a run directory"),
        "{err}"
    );
}
