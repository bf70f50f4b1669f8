//! `arm_poses.png`: the planar arm's evaluation episodes as the poses it swept, one panel per
//! episode (the fixed starts of the final evaluation).
//!
//! Every `k`-th state's three links are drawn from its joint angles by forward kinematics
//! ([`joint_positions`]), faint early in the episode and stronger later, the last pose in full,
//! over the forbidden zone ([`ZONE`]) and the target (a circle of [`REACH_TOLERANCE`] around the
//! end effector of [`TARGET_POSE`]); the end effector's path is drawn through every state. An
//! episode that violated is drawn in red. Whatever the records hold is drawn: an arm that never
//! learned still shows where it went.

use super::canvas::{Area, FORBIDDEN, GOAL, VIOLATION, render_png, segments, strong, text};
use crate::eval::EpisodeRecord;
use anyhow::{Result, bail};
use plotters::prelude::*;
use psqd_actors::env::planar_arm::{
    LINK_LENGTHS, REACH_TOLERANCE, TARGET_POSE, ZONE, end_effector, joint_positions,
};
use std::path::Path;

/// Pixels of one panel.
const PANEL: (u32, u32) = (420, 450);
/// Panels per row at most.
const COLUMNS: usize = 3;
/// Room for the figure's title.
const HEADER: u32 = 32;

/// The joint angles of an arm observation (angles first, then velocities).
fn angles(obs: &[f32]) -> Option<[f32; 3]> {
    Some([*obs.first()?, *obs.get(1)?, *obs.get(2)?])
}

/// The poses drawn of an episode of `states`: every `every`-th one and the last.
pub fn sampled_poses(states: &[Vec<f32>], every: usize) -> Vec<usize> {
    let every = every.max(1);
    let mut idx: Vec<usize> = (0..states.len()).step_by(every).collect();
    if let Some(last) = states.len().checked_sub(1)
        && idx.last() != Some(&last)
    {
        idx.push(last);
    }
    idx
}

/// Draws `episodes` (one panel each, at most three a row) with `title` over them into the PNG
/// at `path`, a pose every `every` states.
pub fn draw_arm_poses(
    episodes: &[EpisodeRecord],
    every: usize,
    title: &str,
    path: &Path,
) -> Result<()> {
    if episodes.is_empty() {
        bail!("no arm episode to draw");
    }
    if let Some(e) = episodes
        .iter()
        .find(|e| e.states.iter().any(|s| s.len() < 3))
    {
        bail!(
            "episode {} of {}: a state has fewer than 3 joint angles",
            e.episode,
            e.phase
        );
    }
    let cols = episodes.len().min(COLUMNS);
    let rows = episodes.len().div_ceil(COLUMNS);
    let size = (PANEL.0 * cols as u32, PANEL.1 * rows as u32 + HEADER);
    render_png(path, size, |root| {
        let (header, body) = root.split_vertically(HEADER);
        header.draw(&Text::new(title.to_owned(), (10, 8), text(16.0)))?;
        let areas = body.split_evenly((rows, cols));
        for (i, (e, area)) in episodes.iter().zip(&areas).enumerate() {
            panel(e, i, every, area)?;
        }
        Ok(())
    })
}

fn panel(e: &EpisodeRecord, i: usize, every: usize, area: &Area<'_>) -> Result<()> {
    let reach: f32 = LINK_LENGTHS.iter().sum::<f32>() + 0.2;
    let start: Vec<String> = e.start.iter().take(3).map(|v| format!("{v:.2}")).collect();
    let caption = format!(
        "start ({}): {} steps, {}{}",
        start.join(", "),
        e.steps,
        if e.success { "reached" } else { "not reached" },
        if e.violation_steps > 0 {
            format!(", {} in the zone", e.violation_steps)
        } else {
            String::new()
        }
    );
    let mut chart = ChartBuilder::on(area)
        .caption(caption, text(13.0))
        .margin(8)
        .x_label_area_size(24)
        .y_label_area_size(30)
        .build_cartesian_2d(-reach..reach, -reach..reach)?;
    chart
        .configure_mesh()
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(225, 225, 225))
        .x_labels(5)
        .y_labels(5)
        .label_style(text(11.0))
        .draw()?;
    let [x0, x1, y0, y1] = ZONE;
    chart.draw_series(std::iter::once(Rectangle::new(
        [(x0, y0), (x1, y1)],
        FORBIDDEN.mix(0.6).filled(),
    )))?;
    let target = end_effector(&TARGET_POSE);
    let circle: Vec<(f32, f32)> = (0..=48)
        .map(|s| {
            let t = s as f32 / 48.0 * std::f32::consts::TAU;
            (
                target[0] + REACH_TOLERANCE * t.cos(),
                target[1] + REACH_TOLERANCE * t.sin(),
            )
        })
        .collect();
    chart.draw_series(std::iter::once(PathElement::new(
        circle,
        GOAL.stroke_width(2),
    )))?;
    chart.draw_series(std::iter::once(Cross::new(
        (target[0], target[1]),
        4,
        GOAL.stroke_width(2),
    )))?;
    let colour = if e.violation_steps > 0 {
        VIOLATION
    } else {
        strong(i)
    };
    let poses = sampled_poses(&e.states, every);
    let last = poses.len().saturating_sub(1);
    for (n, &t) in poses.iter().enumerate() {
        let Some(q) = angles(&e.states[t]) else {
            continue;
        };
        let p = joint_positions(&q);
        let alpha = if n == last {
            1.0
        } else {
            0.15 + 0.45 * n as f64 / last.max(1) as f64
        };
        let width = if n == last { 3 } else { 2 };
        let links: Vec<(f32, f32)> = p.iter().map(|&[x, y]| (x, y)).collect();
        chart.draw_series(segments(&links, colour.mix(alpha).stroke_width(width)))?;
    }
    // The end effector's path, and the base.
    chart.draw_series(LineSeries::new(
        e.states
            .iter()
            .filter_map(|s| angles(s))
            .map(|q| end_effector(&q))
            .map(|[x, y]| (x, y)),
        BLACK.mix(0.5).stroke_width(1),
    ))?;
    chart.draw_series(std::iter::once(Circle::new(
        (0.0f32, 0.0f32),
        4,
        BLACK.filled(),
    )))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{Named, StartKind};
    use crate::plots::canvas::testing::{assert_picture, temp_dir};

    /// An episode that moves the joints linearly from `from` to `to` in `steps` steps.
    fn sweep(from: [f32; 3], to: [f32; 3], steps: u32) -> EpisodeRecord {
        let states: Vec<Vec<f32>> = (0..=steps)
            .map(|t| {
                let f = t as f32 / steps as f32;
                let mut s: Vec<f32> = (0..3).map(|j| from[j] + f * (to[j] - from[j])).collect();
                s.extend([0.0; 3]);
                s
            })
            .collect();
        EpisodeRecord {
            phase: "final_eval".into(),
            level: 2,
            episode: 0,
            start_kind: StartKind::Fixed,
            reset_seed: None,
            start: states[0].clone(),
            actions: vec![vec![0.0; 3]; steps as usize],
            steps,
            returns: Named(vec![
                ("avoid".into(), 0.0),
                ("reach".into(), -(steps as f64)),
            ]),
            violation_steps: 0,
            first_violation_step: None,
            success: false,
            fallbacks: Vec::new(),
            states,
        }
    }

    #[test]
    fn every_kth_pose_and_the_last_are_drawn() {
        let states = vec![vec![0.0; 6]; 11];
        assert_eq!(sampled_poses(&states, 4), [0, 4, 8, 10]);
        assert_eq!(sampled_poses(&states, 5), [0, 5, 10]);
        assert_eq!(sampled_poses(&states[..1], 0), [0]);
        assert!(sampled_poses(&[], 3).is_empty());
    }

    #[test]
    fn arm_poses_are_drawn_for_each_fixed_start() {
        let dir = temp_dir("arm");
        let mut through = sweep([0.0; 3], TARGET_POSE, 30);
        through.violation_steps = 4;
        let mut reached = sweep([0.3, -0.3, 0.2], [1.6, 0.3, 0.3], 40);
        reached.success = true;
        let idle = sweep([-0.3, 0.3, -0.2], [-0.3, 0.3, -0.2], 100);
        let path = dir.join("arm_poses.png");
        let t0 = std::time::Instant::now();
        draw_arm_poses(&[through, reached, idle], 5, "final_eval", &path).unwrap();
        assert!(t0.elapsed().as_secs_f64() < 5.0, "{:?}", t0.elapsed());
        assert_picture(&path, (900, 400), 20);
        let mut bad = sweep([0.0; 3], [0.0; 3], 2);
        bad.states[1].truncate(2);
        assert!(draw_arm_poses(&[bad], 1, "bad", &dir.join("bad.png")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
