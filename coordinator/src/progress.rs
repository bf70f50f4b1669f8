//! What `coordinator up` shows while it runs (`--progress`).
//!
//! On a terminal: one line per phase. The current phase's line is live, drawn by `indicatif`
//! to the terminal's width: a bar against that phase's own budget, with its rate and ETA, or a
//! spinner while it evaluates. When the phase ends, its line is replaced by a plain summary
//! line that stays. Messages (evaluation results, restarts) print above the live line, wrapped
//! to the width. Elsewhere: one plain line a second ([`progress_line`]).

use crate::hub::PhaseProgress;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use psqd_proto::v1 as pb;
use psqd_run::Phase;
use std::time::{Duration, Instant};

/// What `up --progress` asked for: a live display, plain lines, or nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Progress {
    #[default]
    Auto,
    Terminal,
    Lines,
    Off,
}

impl Progress {
    /// `Auto` made concrete: `Terminal` when stderr is a terminal, else `Lines`.
    pub fn resolve(self) -> Self {
        match self {
            Progress::Auto if std::io::IsTerminal::is_terminal(&std::io::stderr()) => {
                Progress::Terminal
            }
            Progress::Auto => Progress::Lines,
            p => p,
        }
    }
}

/// The progress display of one session.
#[derive(Debug)]
pub struct Display {
    mode: Mode,
}

#[derive(Debug)]
enum Mode {
    Terminal(Bars),
    Lines,
    Off,
}

#[derive(Debug)]
struct Bars {
    /// The current phase's name, live line and start.
    current: Option<(String, ProgressBar, Instant)>,
}

/// The phase name without the "(checkpointing)" the status adds while a checkpoint is written.
fn phase_of(status: &pb::RunStatus) -> &str {
    status
        .phase_name
        .split(" (")
        .next()
        .unwrap_or(&status.phase_name)
}

/// What a line says besides its bar: learner rate, losses, actors.
fn detail(s: &pb::RunStatus) -> String {
    let losses: Vec<String> = s
        .subtasks
        .iter()
        .filter(|t| !t.frozen)
        .map(|t| t.loss.map_or("-".into(), |l| format!("{l:.2}")))
        .collect();
    let alive = s.actors.iter().filter(|a| a.alive).count();
    format!(
        "{:.0} upd/s  loss {}  actors {alive}/{}",
        s.learner_updates_per_sec,
        losses.join("/"),
        s.actors.len()
    )
}

fn bar_style() -> ProgressStyle {
    // 15 + 17 + 14 + 9 + 9 columns before the message; `wide_msg` takes what is left of the
    // terminal's width and is cut to fit, so a line never wraps.
    ProgressStyle::with_template(
        "{prefix:<14} {bar:16} {human_pos:>6}/{human_len:<6} {rate:>8} eta {eta:<4} {wide_msg}",
    )
    .expect("a valid template")
    .with_key(
        "rate",
        |state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
            let _ = write!(w, "{:.0}/s", state.per_sec());
        },
    )
    .progress_chars("=> ")
}

fn spinner_style() -> ProgressStyle {
    ProgressStyle::with_template("{prefix:<14} {spinner} {elapsed:>4} {wide_msg}")
        .expect("a valid template")
}

impl Display {
    /// The display for `mode` (`Auto` already resolved to `Terminal` or `Lines`).
    pub fn new(mode: Progress) -> Self {
        let mode = match mode {
            Progress::Terminal => Mode::Terminal(Bars { current: None }),
            Progress::Lines => Mode::Lines,
            Progress::Off | Progress::Auto => Mode::Off,
        };
        Self { mode }
    }

    /// Shows `status` (called about once a second, and when an evaluation starts).
    pub fn update(&mut self, status: &pb::RunStatus, phase: Option<&PhaseProgress>) {
        match &mut self.mode {
            Mode::Lines => eprintln!("{}", progress_line(status, phase)),
            Mode::Off => {}
            Mode::Terminal(bars) => bars.update(status, phase),
        }
    }

    /// Prints a message above the phase lines, wrapped to the terminal's width (or as it is,
    /// without them).
    pub fn message(&self, text: &str) {
        match &self.mode {
            Mode::Terminal(bars) => {
                // The display counts the rows it printed to redraw below them: a line the
                // terminal wraps by itself would throw that count off.
                let wrapped = wrap(text, terminal_width().unwrap_or(80));
                match &bars.current {
                    Some((_, bar, _)) => bar.suspend(|| eprintln!("{wrapped}")),
                    None => eprintln!("{wrapped}"),
                }
            }
            _ => eprintln!("{text}"),
        }
    }

    /// Ends the current phase's line; the display is done.
    pub fn finish(&mut self) {
        if let Mode::Terminal(bars) = &mut self.mode {
            bars.close_current();
        }
    }
}

/// Columns of the terminal on stderr, if it is one.
fn terminal_width() -> Option<usize> {
    // SAFETY: TIOCGWINSZ writes a `winsize` into the struct we pass and nothing else.
    let mut size: libc::winsize = unsafe { std::mem::zeroed() };
    let ok = unsafe { libc::ioctl(libc::STDERR_FILENO, libc::TIOCGWINSZ, &mut size) } == 0;
    (ok && size.ws_col > 0).then_some(usize::from(size.ws_col))
}

/// `text` broken at spaces into rows of fewer than `width` characters; rows after the first of
/// each line are indented by two spaces. A word longer than a row is cut.
pub fn wrap(text: &str, width: usize) -> String {
    let width = width.max(20) - 1;
    let mut out = String::with_capacity(text.len() + 16);
    for (i, line) in text.lines().enumerate() {
        if i > 0 {
            out.push('\n');
        }
        let mut row = 0;
        for word in line.split(' ') {
            let len = word.chars().count();
            if row > 0 && row + 1 + len > width {
                out.push_str("\n  ");
                row = 2;
            } else if row > 0 {
                out.push(' ');
                row += 1;
            }
            let mut rest = word;
            while row + rest.chars().count() > width {
                let take = width.saturating_sub(row).max(1);
                let cut = rest.char_indices().nth(take).map_or(rest.len(), |(b, _)| b);
                out.push_str(&rest[..cut]);
                out.push_str("\n  ");
                row = 2;
                rest = &rest[cut..];
            }
            out.push_str(rest);
            row += rest.chars().count();
        }
    }
    out
}

impl Bars {
    fn close_current(&mut self) {
        if let Some((name, bar, started)) = self.current.take() {
            let secs = started.elapsed().as_secs_f64();
            let budget = bar
                .length()
                .map_or(String::new(), |len| format!("{}/{len}, ", bar.position()));
            bar.finish_and_clear();
            let line = format!("{name:<14} done ({budget}{secs:.0} s)");
            eprintln!("{}", wrap(&line, terminal_width().unwrap_or(80)));
        }
    }

    fn update(&mut self, status: &pb::RunStatus, phase: Option<&PhaseProgress>) {
        let name = phase_of(status).to_owned();
        if self.current.as_ref().is_none_or(|(n, _, _)| *n != name) {
            self.close_current();
            if name == Phase::Done.name() {
                return;
            }
            let bar = match phase {
                Some(p) => {
                    let bar = ProgressBar::new(p.budget);
                    bar.set_style(bar_style());
                    bar
                }
                None => {
                    let bar = ProgressBar::new_spinner();
                    bar.set_style(spinner_style());
                    bar.enable_steady_tick(Duration::from_millis(250));
                    bar
                }
            };
            bar.set_draw_target(ProgressDrawTarget::stderr());
            bar.set_prefix(name.clone());
            self.current = Some((name.clone(), bar, Instant::now()));
        }
        let Some((_, bar, _)) = &self.current else {
            return;
        };
        match phase {
            Some(p) => {
                if bar.length().is_none() {
                    // The learner's first report on a phase that started as a spinner.
                    bar.disable_steady_tick();
                    bar.set_length(p.budget);
                    bar.set_style(bar_style());
                }
                bar.set_position(p.done.min(p.budget));
                bar.set_message(detail(status));
            }
            None if status.phase_name.contains("checkpointing") => {
                bar.set_message("writing the phase's checkpoint")
            }
            None if bar.length().is_none() => {
                bar.set_message(if Phase::parse(&name).is_some_and(Phase::is_eval) {
                    "evaluating".to_owned()
                } else {
                    detail(status)
                })
            }
            None => {}
        }
    }
}

/// One line of progress (`--progress lines`): phase, steps, the phase against its own budget
/// with its ETA, rates, losses.
pub fn progress_line(s: &pb::RunStatus, phase: Option<&PhaseProgress>) -> String {
    let steps: u64 = s
        .actors
        .iter()
        .map(|a| a.env_steps)
        .fold(0, u64::saturating_add);
    let losses: Vec<String> = s
        .subtasks
        .iter()
        .map(|t| {
            format!(
                "{}={}",
                t.name,
                t.loss.map_or("-".into(), |l| format!("{l:.3}"))
            )
        })
        .collect();
    let alive = s.actors.iter().filter(|a| a.alive).count();
    let budget = phase.map_or(String::new(), |p| {
        let eta = s
            .phase_eta_seconds
            .map_or(String::new(), |e| format!(", eta {e:.0}s"));
        format!(" | phase {}/{} {}{eta}", p.done, p.budget, p.unit)
    });
    format!(
        "[{:>5.0}s] {:<16} env {:>8} steps ({:>6.0}/s){budget} | learner {:>6.0} upd/s | replay {:>7} | actors {}/{} | loss {}",
        s.wall_seconds,
        s.phase_name,
        steps,
        s.env_steps_per_sec,
        s.learner_updates_per_sec,
        s.replay_size,
        alive,
        s.actors.len(),
        losses.join(" "),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrapped_rows_fit_the_width_and_keep_every_word() {
        let text = "psqd: zero_shot_eval (level 3): 30 episodes, 0 with violations (0 steps), 2 \
                    successful; mean returns: obstacle -2.7, top_reach -88.0, side_reach -89.5";
        for width in [20, 40, 80, 200] {
            let w = wrap(text, width);
            assert!(w.lines().all(|l| l.chars().count() < width), "{width}: {w}");
            let words: Vec<&str> = w.split_whitespace().collect();
            assert_eq!(words, text.split_whitespace().collect::<Vec<_>>());
        }
        assert_eq!(wrap(text, 200), text);
        let long = "x".repeat(50);
        assert!(wrap(&long, 20).lines().all(|l| l.chars().count() < 20));
        assert_eq!(wrap(&long, 20).replace(['\n', ' '], ""), long);
    }

    #[test]
    fn the_phase_name_drops_the_checkpointing_note() {
        let s = pb::RunStatus {
            phase_name: "adapt[2] (checkpointing)".into(),
            ..Default::default()
        };
        assert_eq!(phase_of(&s), "adapt[2]");
    }
}
