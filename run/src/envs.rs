//! The built-in environments as the run sees them: names, dimensions, subtasks, horizons and
//! the fixed evaluation starts. The physics lives in `psqd-actors`; everything a process needs
//! to agree on about an environment without stepping it (the learner sizing its nets, the
//! coordinator validating a config, evaluation choosing its starts) is here, once.

use psqd_core::EnvSpec;

/// The point navigated around the inverted-U obstacle.
pub mod point_nav {
    /// The name in configs and on the CLI.
    pub const NAME: &str = "point-nav";
    /// Steps per episode before truncation.
    pub const HORIZON: u32 = 101;
    /// Subtask names in priority order (the reward vector's order).
    pub const SUBTASKS: [&str; 5] = [
        "obstacle",
        "top_reach",
        "side_reach",
        "left_reach",
        "summed",
    ];
    /// The ten fixed evaluation starts (`docs/algorithm.md`, "Evaluation").
    pub const FIXED_STARTS: [[f32; 2]; 10] = [
        [-8.0, -9.0],
        [-4.0, -9.0],
        [0.0, -9.0],
        [4.0, -9.0],
        [8.0, -9.0],
        [-7.5, 0.0],
        [-2.0, 0.0],
        [0.0, 0.0],
        [2.0, 0.0],
        [7.5, 0.0],
    ];
}

/// The 3-link arm reaching around the forbidden zone.
pub mod planar_arm {
    /// The name in configs and on the CLI.
    pub const NAME: &str = "planar-arm";
    /// Steps per episode before truncation.
    pub const HORIZON: u32 = 100;
    /// Subtask names in priority order (the reward vector's order).
    pub const SUBTASKS: [&str; 3] = ["avoid", "reach", "summed"];
    /// The ten fixed evaluation start poses (joint angles), spread over the workspace: the end
    /// effector starts in every quadrant around the base. From the first six and the ninth, the
    /// straight joint-space motion to the target pose sweeps a link through the zone (the
    /// shoulder turns from below or beside the zone up to π/2, past it); from the seventh,
    /// eighth and tenth, which start on the zone's far side or folded, it does not (the
    /// environment's tests check both).
    pub const FIXED_STARTS: [[f32; 3]; 10] = [
        [0.0, 0.0, 0.0],   // stretched along +x, under the zone
        [-0.8, 0.0, 0.0],  // stretched down and to the right
        [-1.57, 0.5, 0.5], // pointing down, curling right
        [0.4, -0.9, -0.6], // reaching right, bent down
        [0.2, 0.7, -1.2],  // reaching right, zig-zag
        [-0.4, 1.2, 1.0],  // folded up, tip just right of the base
        [2.6, 0.4, 0.3],   // stretched to the left, past the target
        [3.0, -0.6, -0.6], // pointing left, bent up towards the target
        [-2.4, -0.8, 0.6], // down and to the left: the shoulder's straight path turns through 0
        [1.3, 1.6, 1.2],   // folded over the base, under the target
    ];
}

/// Names of the built-in environments, in the order they are documented.
pub const ENV_NAMES: [&str; 2] = [point_nav::NAME, planar_arm::NAME];

/// A name that is not a built-in environment.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown environment {0:?} (known: point-nav, planar-arm)")]
pub struct UnknownEnv(pub String);

/// The spec of a built-in environment: its dimensions, subtasks in the reward vector's order,
/// and horizon.
pub fn env_spec(name: &str) -> Result<EnvSpec, UnknownEnv> {
    let (obs_dim, action_dim, subtasks, horizon): (usize, usize, &[&str], u32) = match name {
        point_nav::NAME => (2, 2, &point_nav::SUBTASKS, point_nav::HORIZON),
        planar_arm::NAME => (6, 3, &planar_arm::SUBTASKS, planar_arm::HORIZON),
        other => return Err(UnknownEnv(other.to_owned())),
    };
    Ok(EnvSpec {
        name: name.to_owned(),
        obs_dim,
        action_dim,
        subtasks: subtasks.iter().map(|s| (*s).to_owned()).collect(),
        horizon,
    })
}

/// The fixed evaluation starts of a built-in environment (point positions or joint angles).
pub fn fixed_starts(name: &str) -> Result<Vec<Vec<f32>>, UnknownEnv> {
    match name {
        point_nav::NAME => Ok(point_nav::FIXED_STARTS.iter().map(|s| s.to_vec()).collect()),
        planar_arm::NAME => Ok(planar_arm::FIXED_STARTS
            .iter()
            .map(|s| s.to_vec())
            .collect()),
        other => Err(UnknownEnv(other.to_owned())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_has_a_spec_and_fixed_starts_of_its_state_size() {
        for name in ENV_NAMES {
            let spec = env_spec(name).unwrap();
            assert_eq!(spec.name, name);
            let starts = fixed_starts(name).unwrap();
            assert_eq!(starts.len(), 10);
            // Point-nav starts are positions (its whole observation); the arm's are joint
            // angles (half of its observation, the other half being velocities).
            let state = if name == point_nav::NAME {
                spec.obs_dim
            } else {
                spec.obs_dim / 2
            };
            assert!(starts.iter().all(|s| s.len() == state), "{name}");
        }
        assert_eq!(
            env_spec("cartpole").unwrap_err().to_string(),
            "unknown environment \"cartpole\" (known: point-nav, planar-arm)"
        );
        assert!(fixed_starts("cartpole").is_err());
    }
}
