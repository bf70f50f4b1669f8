//! `actor rollout`: drive an environment with actions read as JSON lines, or with a trained
//! arbiter ([`rollout_policy`]), and print every step as a JSON line. Used by people poking at an
//! environment or at a trained agent, and by end-to-end tests.

use crate::env::{Env, EnvError};
use psqd_core::Rng;
use psqd_core::policy::{ArbiterPolicy, PolicyError};
use serde::Serialize;
use serde::ser::SerializeMap;
use std::io::{BufRead, Write};

/// Why a rollout stopped early; the steps printed before it stay valid.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("line {line}: {source} (expected a JSON array of numbers, e.g. [0.5, -1.0])")]
    BadAction {
        line: usize,
        source: serde_json::Error,
    },
    #[error("line {line}: {source}")]
    StepRejected { line: usize, source: EnvError },
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("the policy: {0}")]
    Policy(#[from] PolicyError),
    #[error("the policy's top subtask {0:?} is not one of the environment's")]
    NotASubtask(String),
}

/// Where the episode starts.
#[derive(Debug, Clone, PartialEq)]
pub enum Start {
    /// From the environment's start distribution with this seed.
    Seed(u64),
    /// From this state (point position or joint angles).
    State(Vec<f32>),
}

/// What a finished rollout did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutSummary {
    pub steps: u32,
    /// Action lines left unread because the episode had ended.
    pub ended_early: bool,
}

/// One printed step. Maps keep the subtasks' priority order.
#[derive(Serialize)]
struct StepLine<'a> {
    t: u32,
    obs: &'a [f32],
    rewards: Named<'a, f32>,
    terminals: Named<'a, bool>,
    truncated: bool,
    violation: bool,
}

struct Named<'a, T>(&'a [String], &'a [T]);

impl<T: Serialize> Serialize for Named<'_, T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in self.0.iter().zip(self.1) {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}

fn reset(env: &mut dyn Env, start: &Start) -> Result<Vec<f32>, RolloutError> {
    Ok(match start {
        Start::Seed(seed) => env.reset(*seed)?.to_vec(),
        Start::State(state) => env.reset_to(state)?.to_vec(),
    })
}

fn print_step(
    output: &mut impl Write,
    subtasks: &[String],
    t: u32,
    step: &crate::env::Step<'_>,
) -> Result<(), RolloutError> {
    let record = StepLine {
        t,
        obs: step.obs,
        rewards: Named(subtasks, step.rewards),
        terminals: Named(subtasks, step.terminals),
        truncated: step.truncated,
        violation: step.violation,
    };
    serde_json::to_writer(&mut *output, &record).map_err(std::io::Error::from)?;
    output.write_all(b"\n")?;
    Ok(())
}

/// Runs one episode with a trained arbiter choosing every action (acting with `rng`), one JSON
/// object per step out, the same lines as [`rollout`]. The episode ends as an evaluation's
/// does: at truncation, when the environment ends it, or when the policy's top-priority
/// subtask's terminal fires (the lower subtasks' terminals do not end it).
pub fn rollout_policy(
    env: &mut dyn Env,
    start: &Start,
    policy: &mut ArbiterPolicy,
    top_subtask: &str,
    rng: &mut Rng,
    mut output: impl Write,
) -> Result<RolloutSummary, RolloutError> {
    let subtasks = env.spec().subtasks.clone();
    let top = subtasks
        .iter()
        .position(|s| s == top_subtask)
        .ok_or_else(|| RolloutError::NotASubtask(top_subtask.to_owned()))?;
    let mut obs = reset(env, start)?;
    let mut action = vec![0.0f32; env.spec().action_dim];
    loop {
        policy.act(&obs, rng, &mut action)?;
        let t = env.t() + 1;
        let step = env.step(&action)?;
        print_step(&mut output, &subtasks, t, &step)?;
        let ends = step.truncated || step.terminals[top];
        obs.copy_from_slice(step.obs);
        if ends || env.is_over() {
            output.flush()?;
            return Ok(RolloutSummary {
                steps: t,
                ended_early: false,
            });
        }
    }
}

/// Runs one episode: one action per non-empty input line, one JSON object per step out. The
/// episode ends at truncation or when any subtask's terminal fires; later lines are not read.
pub fn rollout(
    env: &mut dyn Env,
    start: &Start,
    input: impl BufRead,
    mut output: impl Write,
) -> Result<RolloutSummary, RolloutError> {
    reset(env, start)?;
    let subtasks = env.spec().subtasks.clone();
    let mut lines = input.lines().enumerate();
    while let Some((index, line)) = lines.next() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let action: Vec<f32> =
            serde_json::from_str(&line).map_err(|source| RolloutError::BadAction {
                line: index + 1,
                source,
            })?;
        // `t` counts the steps taken, so the first line has t = 1 and truncation comes at the horizon.
        let t = env.t() + 1;
        let step = env
            .step(&action)
            .map_err(|source| RolloutError::StepRejected {
                line: index + 1,
                source,
            })?;
        let ended = step.truncated || step.terminals.iter().any(|&t| t);
        print_step(&mut output, &subtasks, t, &step)?;
        if ended {
            output.flush()?;
            let ended_early = lines.any(|(_, l)| l.map(|l| !l.trim().is_empty()).unwrap_or(false));
            return Ok(RolloutSummary {
                steps: t,
                ended_early,
            });
        }
    }
    output.flush()?;
    Ok(RolloutSummary {
        steps: env.t(),
        ended_early: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::PointNav;

    fn run(
        start: Start,
        input: &str,
    ) -> (Result<RolloutSummary, RolloutError>, Vec<serde_json::Value>) {
        let mut env = PointNav::new();
        let mut out = Vec::new();
        let result = rollout(&mut env, &start, input.as_bytes(), &mut out);
        let lines = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        (result, lines)
    }

    #[test]
    fn prints_one_object_per_step_with_named_rewards_in_priority_order() {
        let (result, lines) = run(Start::State(vec![-9.0, -9.0]), "[3.0, 4.0]\n\n[0.0, 0.0]\n");
        assert_eq!(
            result.unwrap(),
            RolloutSummary {
                steps: 2,
                ended_early: false
            }
        );
        assert_eq!(lines.len(), 2);
        let first = &lines[0];
        assert_eq!(first["t"], 1);
        let obs: Vec<f64> = serde_json::from_value(first["obs"].clone()).unwrap();
        assert!(
            (obs[0] + 8.4).abs() < 1e-5 && (obs[1] + 8.2).abs() < 1e-5,
            "{obs:?}"
        );
        let keys: Vec<&String> = first["rewards"].as_object().unwrap().keys().collect();
        assert_eq!(
            keys,
            [
                "obstacle",
                "top_reach",
                "side_reach",
                "left_reach",
                "summed"
            ]
        );
        assert_eq!(first["rewards"]["top_reach"], -1.0);
        assert_eq!(first["terminals"]["obstacle"], false);
        assert_eq!(first["truncated"], false);
        assert_eq!(first["violation"], false);
    }

    #[test]
    fn stops_at_the_terminal_and_reports_unread_lines() {
        let (result, lines) = run(Start::State(vec![0.0, 2.5]), "[0.0, 1.0]\n[0.0, 1.0]\n");
        assert_eq!(
            result.unwrap(),
            RolloutSummary {
                steps: 1,
                ended_early: true
            }
        );
        assert_eq!(lines[0]["terminals"]["obstacle"], true);
        assert_eq!(lines[0]["violation"], true);
    }

    #[test]
    fn bad_lines_are_errors_naming_the_line() {
        let (result, lines) = run(Start::Seed(1), "[0.1, 0.1]\nnot json\n");
        assert_eq!(lines.len(), 1, "the valid step before the bad line is kept");
        let err = result.unwrap_err().to_string();
        assert!(err.starts_with("line 2:"), "{err}");
        let (result, _) = run(Start::Seed(1), "[0.1]\n");
        assert!(
            result
                .unwrap_err()
                .to_string()
                .contains("action has 1 values, expected 2")
        );
        let (result, lines) = run(Start::State(vec![0.0, 4.0]), "[0.0, 0.0]\n");
        assert!(lines.is_empty());
        assert!(
            result
                .unwrap_err()
                .to_string()
                .contains("inside the obstacle")
        );
    }
}
