//! Every path of a run directory, named once. The coordinator writes them, the learner writes
//! `checkpoints/`, and whatever reads a finished run (evaluation, report, plots, baselines,
//! sweeps, export, `coordinator status --run-dir`) finds its files through here.
//!
//! ```text
//! RUN_DIR/lock             held (flock) by the one coordinator that owns the run
//! RUN_DIR/config.toml      resolved configuration
//! RUN_DIR/run_state.json   where the run is (for --resume), the evaluations so far
//! RUN_DIR/token            the actors' token; control.token the learner's and the operator's
//! RUN_DIR/tickets/         each spawned actor's ticket (`actor-<id>`), new at each start
//! RUN_DIR/endpoint.json    where the live run answers (`coordinator status --run-dir`)
//! RUN_DIR/checkpoints/     one directory per phase end (+ periodic/interrupted), LATEST
//! RUN_DIR/eval/<phase>.jsonl  every evaluated episode, whole
//! RUN_DIR/metrics.jsonl    one status line per second
//! RUN_DIR/summary.json     the results (wall_seconds, zero_shot_eval, final_eval, …)
//! RUN_DIR/report.md        the same for people, with RUN_DIR/plots/*.png
//! RUN_DIR/policy/<phase>.safetensors  the agent each evaluation evaluated
//! RUN_DIR/logs/            the children's logs
//! RUN_DIR/epsilon/         what each constraint's slack would forbid (`coordinator epsilon`)
//! ```

use crate::Phase;
use std::path::{Path, PathBuf};

/// A run directory and the paths in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir(PathBuf);

impl RunDir {
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self(path.into())
    }

    /// The directory itself.
    pub fn path(&self) -> &Path {
        &self.0
    }

    pub fn lock(&self) -> PathBuf {
        self.0.join("lock")
    }

    pub fn config(&self) -> PathBuf {
        self.0.join("config.toml")
    }

    pub fn state(&self) -> PathBuf {
        self.0.join("run_state.json")
    }

    /// The actors' token.
    pub fn token(&self) -> PathBuf {
        self.0.join("token")
    }

    /// The learner's and the operator's token, new each session.
    pub fn control_token(&self) -> PathBuf {
        self.0.join(CONTROL_TOKEN_FILE)
    }

    /// The spawned actors' tickets.
    pub fn tickets(&self) -> PathBuf {
        self.0.join("tickets")
    }

    /// The ticket of the process started for spawned actor `id`.
    pub fn ticket(&self, id: u32) -> PathBuf {
        self.tickets().join(format!("actor-{id}"))
    }

    pub fn endpoint(&self) -> PathBuf {
        self.0.join(ENDPOINT_FILE)
    }

    pub fn checkpoints(&self) -> PathBuf {
        self.0.join("checkpoints")
    }

    /// The evaluation records' directory.
    pub fn evals(&self) -> PathBuf {
        self.0.join("eval")
    }

    /// The records of one evaluation phase.
    pub fn eval_records(&self, phase: Phase) -> PathBuf {
        self.eval_records_named(&phase.name())
    }

    /// A records file by its stem (a phase's name, or e.g. a re-evaluation's `final_eval-1000`).
    pub fn eval_records_named(&self, stem: &str) -> PathBuf {
        self.evals().join(format!("{stem}.jsonl"))
    }

    pub fn metrics(&self) -> PathBuf {
        self.0.join(crate::metrics::FILE)
    }

    pub fn summary(&self) -> PathBuf {
        self.0.join("summary.json")
    }

    pub fn report(&self) -> PathBuf {
        self.0.join("report.md")
    }

    pub fn plots(&self) -> PathBuf {
        self.0.join(PLOTS_DIR)
    }

    /// What `coordinator epsilon` writes by default.
    pub fn epsilon(&self) -> PathBuf {
        self.0.join("epsilon")
    }

    /// The files a run replaces whole, by an atomic rename (a crash may leave their temporary
    /// siblings, which the next coordinator removes).
    pub fn replaced_whole(&self) -> [PathBuf; 6] {
        [
            self.state(),
            self.config(),
            self.token(),
            self.control_token(),
            self.summary(),
            self.report(),
        ]
    }

    /// The agent an evaluation evaluated, as `coordinator up` leaves it for `actor rollout
    /// --policy` and other readers (`policy/<phase>.safetensors`).
    pub fn policy(&self, eval_phase: Phase) -> PathBuf {
        self.policies().join(format!("{eval_phase}.safetensors"))
    }

    /// The baselines beside PSQD (`coordinator baselines`): their runs and `summary.json`.
    pub fn baselines(&self) -> PathBuf {
        self.0.join("baselines")
    }

    /// The folder of the evaluated agents.
    pub fn policies(&self) -> PathBuf {
        self.0.join("policy")
    }

    pub fn logs(&self) -> PathBuf {
        self.0.join("logs")
    }

    /// A child's log (`learner.log`, `actor-0.log`, …).
    pub fn log(&self, name: &str) -> PathBuf {
        self.logs().join(format!("{name}.log"))
    }
}

/// The file of the learner's and the operator's token.
pub const CONTROL_TOKEN_FILE: &str = "control.token";
/// The folder of a run's figures, also as `report.md` links them.
pub const PLOTS_DIR: &str = "plots";
/// The file where a live run says where it answers.
pub const ENDPOINT_FILE: &str = "endpoint.json";

impl AsRef<Path> for RunDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_the_documented_ones() {
        let d = RunDir::new("/r");
        assert_eq!(d.config(), Path::new("/r/config.toml"));
        assert_eq!(d.state(), Path::new("/r/run_state.json"));
        assert_eq!(d.control_token(), Path::new("/r/control.token"));
        assert_eq!(
            d.eval_records(Phase::Eval(2)),
            Path::new("/r/eval/eval[2].jsonl")
        );
        assert_eq!(d.log("actor-1"), Path::new("/r/logs/actor-1.log"));
        assert_eq!(d.summary(), Path::new("/r/summary.json"));
    }
}
