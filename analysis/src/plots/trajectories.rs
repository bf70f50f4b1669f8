//! `trajectories.png`: point-nav episodes of each evaluation, one panel per evaluated phase.
//!
//! Each panel shows the state box `[−10, 10]²`, the inverted-U obstacle (the environment's own
//! [`RECTANGLES`]), the goal lines `y = 7` and `x = 7`, every random-start episode as a faint
//! line and every fixed-start episode in a strong colour of its own, each with a dot at its
//! start. An episode that violated is drawn in red whatever its start, with a cross on the
//! state of its first violation. The title counts the violating and the successful episodes.

use super::canvas::{FALLBACK, FORBIDDEN, GOAL, VIOLATION, render_png, segments, strong, text};
use crate::eval::{EpisodeRecord, StartKind};
use anyhow::{Result, bail};
use plotters::prelude::*;
use psqd_actors::env::point_nav::{BOUND, REACH, RECTANGLES};
use std::path::Path;

/// The episodes of one evaluation (one panel).
#[derive(Debug, Clone)]
pub struct Panel {
    /// The evaluation phase (`zero_shot_eval`, `eval[2]`, …, `final_eval`).
    pub phase: String,
    pub episodes: Vec<EpisodeRecord>,
}

/// Pixels of one panel.
const PANEL: (u32, u32) = (440, 470);
/// Panels per row at most.
const COLUMNS: usize = 3;
/// Room for the legend line under the panels.
const LEGEND: u32 = 30;

/// The panel title: the phase, its violating episodes and its successes.
pub fn title(p: &Panel) -> String {
    let violating = p.episodes.iter().filter(|e| e.violation_steps > 0).count();
    let successes = p.episodes.iter().filter(|e| e.success).count();
    format!(
        "{}: {violating} violating, {successes}/{} reached the goal",
        p.phase,
        p.episodes.len()
    )
}

/// Draws `panels` side by side (at most three a row) into the PNG at `path`.
pub fn draw_trajectories(panels: &[Panel], path: &Path) -> Result<()> {
    if panels.is_empty() {
        bail!("no evaluation to draw");
    }
    let cols = panels.len().min(COLUMNS);
    let rows = panels.len().div_ceil(COLUMNS);
    let size = (PANEL.0 * cols as u32, PANEL.1 * rows as u32 + LEGEND);
    render_png(path, size, |root| {
        let (grid, legend) = root.split_vertically(size.1 - LEGEND);
        let areas = grid.split_evenly((rows, cols));
        for (p, area) in panels.iter().zip(&areas) {
            draw_panel(p, area)?;
        }
        legend.draw(&Text::new(
            "strong: fixed starts (dot = start); faint: random starts; red: violating \
             (cross = first violation); orange ring: the arbiter fell back; green: goal lines \
             y = 7, x = 7",
            (10, 8),
            text(13.0),
        ))?;
        Ok(())
    })
}

fn draw_panel(p: &Panel, area: &super::canvas::Area<'_>) -> Result<()> {
    let r = BOUND + 0.5;
    let mut chart = ChartBuilder::on(area)
        .caption(title(p), text(14.0))
        .margin(8)
        .x_label_area_size(24)
        .y_label_area_size(30)
        .build_cartesian_2d(-r..r, -r..r)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(5)
        .y_labels(5)
        .label_style(text(11.0))
        .draw()?;
    // The box, the obstacle, the goal lines.
    let b = BOUND;
    chart.draw_series(std::iter::once(PathElement::new(
        vec![(-b, -b), (b, -b), (b, b), (-b, b), (-b, -b)],
        BLACK.stroke_width(1),
    )))?;
    chart.draw_series(RECTANGLES.iter().map(|&[x0, x1, y0, y1]| {
        Rectangle::new([(x0, y0), (x1, y1)], FORBIDDEN.mix(0.55).filled())
    }))?;
    chart.draw_series([
        PathElement::new(vec![(-b, REACH), (b, REACH)], GOAL.stroke_width(1)),
        PathElement::new(vec![(REACH, -b), (REACH, b)], GOAL.stroke_width(1)),
    ])?;
    // Random starts first (underneath), then fixed starts, then every violation on top.
    let xy = |s: &Vec<f32>| {
        (
            s.first().copied().unwrap_or(0.0),
            s.get(1).copied().unwrap_or(0.0),
        )
    };
    let mut order: Vec<(usize, &EpisodeRecord)> = p.episodes.iter().enumerate().collect();
    order.sort_by_key(|(_, e)| (e.violation_steps > 0, e.start_kind == StartKind::Fixed));
    let mut fixed = 0usize;
    let fixed_index: Vec<usize> = p
        .episodes
        .iter()
        .map(|e| {
            let i = fixed;
            if e.start_kind == StartKind::Fixed {
                fixed += 1;
            }
            i
        })
        .collect();
    for (i, e) in order {
        let violated = e.violation_steps > 0;
        let is_fixed = e.start_kind == StartKind::Fixed;
        let colour = match (violated, is_fixed) {
            (true, true) => VIOLATION.to_rgba(),
            (true, false) => VIOLATION.mix(0.5),
            (false, true) => strong(fixed_index[i]).to_rgba(),
            (false, false) => RGBColor(70, 110, 170).mix(0.3),
        };
        let width = if is_fixed { 2 } else { 1 };
        let path: Vec<(f32, f32)> = e.states.iter().map(xy).collect();
        chart.draw_series(segments(&path, colour.stroke_width(width)))?;
        let start = xy(&e.start);
        let dot = if is_fixed { 4 } else { 2 };
        chart.draw_series(std::iter::once(Circle::new(start, dot, colour.filled())))?;
        // Where the constraints had no action in common and the arbiter fell back.
        chart.draw_series(
            e.fallbacks
                .iter()
                .filter_map(|f| e.states.get(f.step as usize))
                .map(|s| Circle::new(xy(s), 3, FALLBACK.stroke_width(1))),
        )?;
        if let Some(s) = e
            .first_violation_step
            .and_then(|t| e.states.get(t as usize))
        {
            chart.draw_series(std::iter::once(Cross::new(
                xy(s),
                5,
                VIOLATION.stroke_width(2),
            )))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Named;
    use crate::plots::canvas::testing::{assert_picture, temp_dir};

    /// A straight episode from `start` by `step` for `steps` steps.
    fn episode(start: [f32; 2], step: [f32; 2], steps: u32, kind: StartKind) -> EpisodeRecord {
        let states: Vec<Vec<f32>> = (0..=steps)
            .map(|t| vec![start[0] + step[0] * t as f32, start[1] + step[1] * t as f32])
            .collect();
        let inside = |s: &Vec<f32>| {
            RECTANGLES
                .iter()
                .any(|&[x0, x1, y0, y1]| (x0..=x1).contains(&s[0]) && (y0..=y1).contains(&s[1]))
        };
        let first = states.iter().position(inside).map(|t| t as u32);
        let last = states.last().unwrap().clone();
        EpisodeRecord {
            phase: "final_eval".into(),
            level: 3,
            episode: 0,
            start_kind: kind,
            reset_seed: None,
            start: start.to_vec(),
            actions: vec![step.to_vec(); steps as usize],
            steps,
            returns: Named(vec![("obstacle".into(), 0.0)]),
            violation_steps: u64::from(first.is_some()),
            first_violation_step: first,
            success: last[0] >= REACH && last[1] >= REACH,
            fallbacks: Vec::new(),
            states,
        }
    }

    #[test]
    fn panels_of_each_phase_are_drawn_and_titled_with_their_counts() {
        let dir = temp_dir("trajectories");
        // Up the right side to the corner, into the obstacle, and a faint random one.
        let final_eval = vec![
            episode([8.0, -9.0], [0.0, 0.17], 100, StartKind::Fixed),
            episode([0.0, 0.0], [0.0, 0.5], 7, StartKind::Fixed),
            episode([1.0, -6.0], [0.1, 0.0], 30, StartKind::Random),
        ];
        let panels = vec![
            Panel {
                phase: "zero_shot_eval".into(),
                episodes: final_eval[..1].to_vec(),
            },
            Panel {
                phase: "final_eval".into(),
                episodes: final_eval.clone(),
            },
        ];
        assert_eq!(
            title(&panels[1]),
            "final_eval: 1 violating, 1/3 reached the goal"
        );
        let path = dir.join("trajectories.png");
        let t0 = std::time::Instant::now();
        draw_trajectories(&panels, &path).unwrap();
        assert!(t0.elapsed().as_secs_f64() < 5.0, "{:?}", t0.elapsed());
        assert_picture(&path, (800, 400), 20);
        assert!(draw_trajectories(&[], &dir.join("none.png")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
