//! The records a run writes and every reader of a run directory reads: evaluation results
//! (`summary.json`'s `zero_shot_eval`/`final_eval` objects), whole evaluated episodes (the lines
//! of `eval/<phase>.jsonl`) and the run state (`run_state.json`, what `--resume` continues from).

use serde::ser::SerializeMap;
use serde::{Deserialize, Serialize};

/// One fixed start's episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FixedStartResult {
    pub start: Vec<f32>,
    pub violation_steps: u64,
    pub final_obs: Vec<f32>,
    pub steps: u32,
    /// Return per subtask (priority order).
    pub returns: Named,
    /// The evaluated level's goal was reached (the environment's `success` at that level).
    #[serde(default)]
    pub success: bool,
}

/// Values named by subtask, serialised as a JSON object in priority order.
#[derive(Debug, Clone, PartialEq)]
pub struct Named(pub Vec<(String, f64)>);

impl Serialize for Named {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Named {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Named;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("an object of subtask names to numbers")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut m: A) -> Result<Named, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, f64>()? {
                    out.push((k, v));
                }
                Ok(Named(out))
            }
        }
        d.deserialize_map(V)
    }
}

impl Named {
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0.iter().find(|(k, _)| k == name).map(|(_, v)| *v)
    }
}

/// The `E` object of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Phase this evaluates (`zero_shot_eval`, `eval[2]`, `final_eval`).
    pub phase: String,
    /// Priority level of the evaluated arbiter.
    pub level: usize,
    pub episodes: u64,
    pub violation_episodes: u64,
    /// Episodes that reached the level's goal (point-nav: `y ≥ 7` at level 2, `x, y ≥ 7` at
    /// level 3; planar arm: the target).
    #[serde(default)]
    pub success_episodes: u64,
    pub violation_steps: u64,
    /// Mean return per subtask over all episodes.
    pub returns: Named,
    pub fixed_starts: Vec<FixedStartResult>,
    /// Weights version of the evaluated nets.
    pub weights_version: u64,
    /// Random-start episodes and the seed they were drawn from (the fixed starts come first).
    #[serde(default)]
    pub random_starts: usize,
    #[serde(default)]
    pub seed: u64,
    /// Steps at which the arbiter fell back below the evaluated level (the constraints' indifference
    /// spaces had no candidate in common), and the episodes with any.
    #[serde(default)]
    pub fallback_steps: u64,
    #[serde(default)]
    pub fallback_episodes: u64,
    /// The fallback steps by the level the arbiter acted at instead: `[k]` counts the steps at
    /// level `k + 1` (following subtask `k` under the constraints above it, since the next
    /// constraint's indifference space shared no candidate with theirs), one entry per level
    /// below the evaluated one.
    #[serde(default)]
    pub fallback_levels: Vec<u64>,
}

/// One step at which the arbiter fell back (`docs/algorithm.md`, "When the constraints cannot
/// all be met").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fallback {
    /// `t` of the state `states[t]` the arbiter acted in (its action is `actions[t]`).
    pub step: u32,
    /// The level it acted at, below the episode's.
    pub level: usize,
}

/// Where an episode started from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartKind {
    /// One of the environment's documented fixed starts.
    Fixed,
    /// `Env::reset(reset_seed)`.
    Random,
}

/// One evaluated episode, whole: a line of `eval/<phase>.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub phase: String,
    pub level: usize,
    /// Position in the evaluation (fixed starts first).
    pub episode: usize,
    pub start_kind: StartKind,
    /// The seed `reset` drew a random start from.
    pub reset_seed: Option<u64>,
    pub start: Vec<f32>,
    /// `s_0 … s_T`: the start and every state after a step (`steps + 1` rows).
    pub states: Vec<Vec<f32>>,
    /// `a_0 … a_{T−1}`, as the policy chose them (the environment clips them itself).
    pub actions: Vec<Vec<f32>>,
    pub steps: u32,
    /// Return per subtask (priority order).
    pub returns: Named,
    pub violation_steps: u64,
    /// 1-based step `t` of the first violation (`states[t]` is the violating state).
    pub first_violation_step: Option<u32>,
    pub success: bool,
    /// The steps at which the arbiter fell back below the episode's level; absent when none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fallbacks: Vec<Fallback>,
}

impl EpisodeRecord {
    /// An episode at its start state `s0`, nothing played yet (an empty phase and a fixed
    /// start until the caller names them).
    pub fn unplayed(s0: Vec<f32>) -> Self {
        Self {
            phase: String::new(),
            level: 0,
            episode: 0,
            start_kind: StartKind::Fixed,
            reset_seed: None,
            start: s0.clone(),
            states: vec![s0],
            actions: Vec::new(),
            steps: 0,
            returns: Named(Vec::new()),
            violation_steps: 0,
            first_violation_step: None,
            success: false,
            fallbacks: Vec::new(),
        }
    }
}

/// Where a run is, written at every phase boundary so `--resume` can continue.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunStateFile {
    pub run_id: String,
    /// The phase to continue in.
    pub phase: String,
    /// Checkpoint the phase starts from (the last phase end).
    pub checkpoint: Option<String>,
    /// Evaluations so far, by phase name.
    pub evals: Vec<EvalResult>,
    /// Wall time spent in earlier sessions of this run.
    pub wall_seconds_before: f64,
}
