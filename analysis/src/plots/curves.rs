//! `learning_curves.png`: per subtask, against the run's environment steps, the actors' recent
//! training-episode returns (top row) and the learner's TD loss (bottom row, log scale), with a
//! vertical line where a phase begins (named where a training phase begins).
//!
//! The data are the status lines of `metrics.jsonl` ([`Curves::from_metrics`]): `subtasks[].loss`,
//! `actors[].recent_returns` (averaged over the actors that have finished an episode), `phase`,
//! and the actors' `env_steps` summed. A coordinator session counts steps from zero, so where the
//! sum drops (a resumed run) the steps before are carried over and the axis keeps rising.

use super::canvas::{Area, render_png, segments, short_number, strong, text};
use anyhow::{Result, bail};
use plotters::prelude::*;
use psqd_run::Phase;
use serde_json::Value;
use std::path::Path;

/// Learning curves of one run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Curves {
    /// Subtask names in priority order.
    pub subtasks: Vec<String>,
    /// The run's environment steps at each status line.
    pub env_steps: Vec<f64>,
    /// `loss[k][t]`: subtask `k`'s latest TD loss at line `t` (none before its first update).
    pub loss: Vec<Vec<Option<f64>>>,
    /// `returns[k][t]`: subtask `k`'s return averaged over the actors' latest episodes.
    pub returns: Vec<Vec<Option<f64>>>,
    /// Where each phase after the first began: (environment steps, phase name).
    pub phase_starts: Vec<(f64, String)>,
}

/// A status line's phase without the `(checkpointing)` note.
fn phase_of(line: &Value) -> &str {
    let p = line["phase"].as_str().unwrap_or("");
    p.split(" (").next().unwrap_or(p)
}

impl Curves {
    /// The curves in status lines as `metrics.jsonl` holds them (older lines without
    /// `recent_returns` simply give no returns).
    pub fn from_metrics(lines: &[Value]) -> Self {
        let subtasks: Vec<String> = lines
            .iter()
            .find_map(|l| l["subtasks"].as_array().filter(|s| !s.is_empty()))
            .map(|s| {
                s.iter()
                    .map(|t| t["name"].as_str().unwrap_or("?").to_owned())
                    .collect()
            })
            .unwrap_or_default();
        let n = subtasks.len();
        let mut c = Curves {
            loss: vec![Vec::with_capacity(lines.len()); n],
            returns: vec![Vec::with_capacity(lines.len()); n],
            subtasks,
            ..Self::default()
        };
        let (mut carried, mut last_sum) = (0.0f64, 0.0f64);
        let mut last_phase: Option<&str> = None;
        for line in lines {
            let actors = line["actors"].as_array().map(Vec::as_slice).unwrap_or(&[]);
            let sum: f64 = actors.iter().filter_map(|a| a["env_steps"].as_f64()).sum();
            if sum < last_sum {
                carried += last_sum;
            }
            last_sum = sum;
            let x = carried + sum;
            c.env_steps.push(x);
            let phase = phase_of(line);
            if last_phase.is_some_and(|p| p != phase) {
                c.phase_starts.push((x, phase.to_owned()));
            }
            last_phase = Some(phase);
            for k in 0..n {
                c.loss[k].push(line["subtasks"][k]["loss"].as_f64());
                let r: Vec<f64> = actors
                    .iter()
                    .filter_map(|a| a["recent_returns"][k].as_f64())
                    .collect();
                c.returns[k].push((!r.is_empty()).then(|| r.iter().sum::<f64>() / r.len() as f64));
            }
        }
        c
    }

    /// The phase starts as drawn: starts closer than 1% of the axis to the one before are one
    /// line, named by the last training phase among them (else by the first).
    pub fn phase_marks(&self) -> Vec<(f64, String)> {
        let span = self.env_steps.last().copied().unwrap_or(0.0)
            - self.env_steps.first().copied().unwrap_or(0.0);
        let near = 0.01 * span.max(1.0);
        let training = |p: &str| Phase::parse(p).is_some_and(|p| p.is_training());
        let mut out: Vec<(f64, String)> = Vec::new();
        for (x, p) in &self.phase_starts {
            match out.last_mut() {
                Some((x0, name)) if x - *x0 <= near => {
                    if training(p) {
                        name.clone_from(p);
                    }
                }
                _ => out.push((*x, p.clone())),
            }
        }
        out
    }
}

/// Pixels of one panel.
const PANEL: (u32, u32) = (380, 300);
/// Room for the figure's title.
const HEADER: u32 = 32;

/// Draws `c` into the PNG at `path`: returns on top, losses below, a column per subtask.
pub fn draw_learning_curves(c: &Curves, title: &str, path: &Path) -> Result<()> {
    let n = c.subtasks.len();
    if n == 0 || c.env_steps.is_empty() {
        bail!("no status lines with subtasks to draw");
    }
    let width = (PANEL.0 * n as u32).max(600);
    let size = (width, 2 * PANEL.1 + HEADER);
    let marks = c.phase_marks();
    render_png(path, size, |root| {
        let (header, body) = root.split_vertically(HEADER);
        header.draw(&Text::new(title.to_owned(), (10, 8), text(16.0)))?;
        let cells = body.split_evenly((2, n));
        for k in 0..n {
            let name = &c.subtasks[k];
            series_panel(
                &cells[k],
                &format!("{name}: training-episode return"),
                &c.env_steps,
                &c.returns[k],
                Scale::Linear,
                strong(k),
                &marks,
            )?;
            series_panel(
                &cells[n + k],
                &format!("{name}: TD loss"),
                &c.env_steps,
                &c.loss[k],
                Scale::Log,
                strong(k),
                &marks,
            )?;
        }
        Ok(())
    })
}

/// How a panel's values map to its y axis.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Scale {
    Linear,
    /// `log10` of the values (those ≤ 0 left out), labelled with the values themselves.
    Log,
}

/// A positive number with three significant digits (`3.16`, `0.0316`, `1000`), trailing zeros
/// dropped; scientific notation when very small or large.
fn significant(v: f64) -> String {
    if !(1e-3..1e5).contains(&v.abs()) {
        return short_number(v);
    }
    let decimals = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        s
    }
}

fn series_panel(
    area: &Area<'_>,
    title: &str,
    xs: &[f64],
    ys: &[Option<f64>],
    scale: Scale,
    colour: RGBColor,
    marks: &[(f64, String)],
) -> Result<()> {
    let ys: Vec<Option<f64>> = ys
        .iter()
        .map(|v| match (scale, v) {
            (Scale::Log, Some(v)) if *v > 0.0 => Some(v.log10()),
            (Scale::Log, _) => None,
            (Scale::Linear, v) => v.filter(|v| v.is_finite()),
        })
        .collect();
    let present: Vec<f64> = ys.iter().flatten().copied().collect();
    let x0 = xs.first().copied().unwrap_or(0.0);
    let x1 = xs.last().copied().unwrap_or(1.0).max(x0 + 1.0);
    let (mut lo, mut hi) = present
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if present.is_empty() {
        (lo, hi) = (0.0, 1.0);
    } else if hi - lo < 1e-9 {
        (lo, hi) = (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    let (lo, hi) = (lo - pad, hi + pad);
    let mut chart = ChartBuilder::on(area)
        .caption(title, text(14.0))
        .margin(8)
        .x_label_area_size(24)
        .y_label_area_size(52)
        .build_cartesian_2d(x0..x1, lo..hi)?;
    let ylabel = |v: &f64| match scale {
        Scale::Linear => short_number(*v),
        Scale::Log => significant(10f64.powf(*v)),
    };
    chart
        .configure_mesh()
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(215, 215, 215))
        .x_labels(4)
        .y_labels(5)
        .x_label_formatter(&|v| short_number(*v))
        .y_label_formatter(&ylabel)
        .label_style(text(11.0))
        .draw()?;
    // Every boundary is a line; only training phases are named (an evaluation takes no
    // environment steps, so its name would sit on top of the next phase's).
    let training = |name: &str| Phase::parse(name).is_some_and(Phase::is_training);
    for (x, name) in marks {
        let grey = if training(name) { 150 } else { 205 };
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(*x, lo), (*x, hi)],
            RGBColor(grey, grey, grey).stroke_width(1),
        )))?;
    }
    for (x, name) in marks.iter().filter(|(_, n)| training(n)) {
        chart.draw_series(std::iter::once(Text::new(
            format!(" {name}"),
            (*x, hi),
            text(11.0).color(&RGBColor(90, 90, 90)),
        )))?;
    }
    if present.is_empty() {
        let mid = ((x0 + x1) / 2.0, (lo + hi) / 2.0);
        chart.draw_series(std::iter::once(Text::new(
            "nothing recorded".to_owned(),
            mid,
            text(13.0),
        )))?;
        return Ok(());
    }
    // A line through each run of consecutive values.
    let mut segment: Vec<(f64, f64)> = Vec::new();
    let mut flush = |segment: &mut Vec<(f64, f64)>| -> Result<()> {
        if segment.len() == 1 {
            chart.draw_series(std::iter::once(Circle::new(segment[0], 2, colour.filled())))?;
        } else if segment.len() > 1 {
            chart.draw_series(segments(segment, colour.stroke_width(2)))?;
        }
        segment.clear();
        Ok(())
    };
    for (x, y) in xs.iter().zip(&ys) {
        match y {
            Some(y) => segment.push((*x, *y)),
            None => flush(&mut segment)?,
        }
    }
    flush(&mut segment)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plots::canvas::testing::{assert_picture, temp_dir};
    use serde_json::json;

    fn line(phase: &str, steps: [u64; 2], loss: Option<f64>, returns: Option<[f64; 2]>) -> Value {
        let actor = |s: u64| {
            json!({"actor_id": 0, "env_steps": s,
                   "recent_returns": returns.map_or(vec![], |r| r.to_vec())})
        };
        json!({
            "phase": phase,
            "subtasks": [{"name": "obstacle", "loss": loss}, {"name": "top_reach", "loss": loss.map(|l| 2.0 * l)}],
            "actors": [actor(steps[0]), actor(steps[1])],
        })
    }

    /// A run of `pretrain` → evaluation → `adapt[2]`, resumed (the counters restart) in
    /// `adapt[2]`.
    fn lines() -> Vec<Value> {
        let mut v = vec![line("pretrain", [0, 0], None, None)];
        for t in 1..40u64 {
            let l = Some(1.0 / t as f64);
            v.push(line(
                "pretrain",
                [50 * t, 60 * t],
                l,
                Some([-(t as f64), -20.0]),
            ));
        }
        v.push(line(
            "pretrain (checkpointing)",
            [2000, 2400],
            Some(0.02),
            None,
        ));
        v.push(line("zero_shot_eval", [2000, 2400], Some(0.02), None));
        v.push(line(
            "adapt[2]",
            [2000, 2400],
            Some(0.02),
            Some([-1.0, -9.0]),
        ));
        v.push(line(
            "adapt[2]",
            [2500, 2900],
            Some(0.03),
            Some([-1.0, -8.0]),
        ));
        v.push(line("adapt[2]", [100, 100], Some(0.03), Some([-1.0, -7.0])));
        v
    }

    #[test]
    fn curves_average_the_actors_carry_steps_over_a_resume_and_mark_phases() {
        let c = Curves::from_metrics(&lines());
        assert_eq!(c.subtasks, ["obstacle", "top_reach"]);
        assert_eq!(c.env_steps.len(), 45);
        assert_eq!(c.env_steps[1], 110.0);
        // The resumed session's 200 steps come after the 5400 before.
        assert_eq!(*c.env_steps.last().unwrap(), 5600.0);
        assert!(c.env_steps.windows(2).all(|w| w[1] >= w[0]));
        assert_eq!(c.loss[0][0], None);
        assert_eq!(c.loss[1][1], Some(2.0));
        assert_eq!(c.returns[0][2], Some(-2.0), "both actors report −2");
        assert_eq!(c.returns[1][40], None, "no actor reported returns");
        let starts: Vec<&str> = c.phase_starts.iter().map(|(_, p)| p.as_str()).collect();
        assert_eq!(starts, ["zero_shot_eval", "adapt[2]"]);
        assert_eq!(c.phase_marks(), [(4400.0, "adapt[2]".to_owned())]);
    }

    #[test]
    fn log_labels_have_three_significant_digits() {
        assert_eq!(significant(3.16227), "3.16");
        assert_eq!(significant(0.0316227), "0.0316");
        assert_eq!(significant(10.0), "10");
        assert_eq!(significant(1000.0), "1000");
        assert_eq!(significant(316.227), "316");
        assert_eq!(significant(1e6), "1.0e6");
    }

    #[test]
    fn learning_curves_are_drawn_even_where_a_series_is_empty() {
        let dir = temp_dir("curves");
        let c = Curves::from_metrics(&lines());
        let path = dir.join("learning_curves.png");
        let t0 = std::time::Instant::now();
        draw_learning_curves(&c, "run r1", &path).unwrap();
        assert!(t0.elapsed().as_secs_f64() < 5.0, "{:?}", t0.elapsed());
        assert_picture(&path, (700, 600), 20);
        // Old metrics without returns: the returns row says so instead of failing.
        let old: Vec<Value> = lines()
            .into_iter()
            .map(|mut l| {
                for a in l["actors"].as_array_mut().unwrap() {
                    a.as_object_mut().unwrap().remove("recent_returns");
                }
                l
            })
            .collect();
        let c = Curves::from_metrics(&old);
        assert!(c.returns.iter().flatten().all(Option::is_none));
        draw_learning_curves(&c, "old run", &path).unwrap();
        assert_picture(&path, (700, 600), 20);
        assert!(draw_learning_curves(&Curves::default(), "empty", &dir.join("e.png")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
