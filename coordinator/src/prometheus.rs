//! The run's metrics in the Prometheus text format (version 0.0.4), served at `GET /metrics` on
//! `metrics_listen`. [`render`] is pure: it turns what the hub knows into the exposition text;
//! [`serve`] answers HTTP/1.1 requests with it.
//!
//! Every series has the prefix `psqd_`. Counters end in `_total`. Labels: `subtask` (priority
//! order also in `priority`), `actor`, `phase` (an evaluation's phase name).

use crate::hub::Hub;
use std::fmt::Write as _;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The content type of the exposition format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Escapes a label value (backslash, quote, newline).
fn label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// The text being built: one `# HELP`/`# TYPE` header per family, then its samples.
struct Text(String);

impl Text {
    fn family(&mut self, name: &str, kind: &str, help: &str) {
        let _ = writeln!(self.0, "# HELP psqd_{name} {help}");
        let _ = writeln!(self.0, "# TYPE psqd_{name} {kind}");
    }

    fn sample(&mut self, name: &str, labels: &[(&str, &str)], value: f64) {
        let _ = write!(self.0, "psqd_{name}");
        if !labels.is_empty() {
            let inner: Vec<String> = labels
                .iter()
                .map(|(k, v)| format!("{k}=\"{}\"", label(v)))
                .collect();
            let _ = write!(self.0, "{{{}}}", inner.join(","));
        }
        // Prometheus spells the non-finite values +Inf, -Inf and NaN.
        let v = if value.is_nan() {
            "NaN".to_owned()
        } else if value.is_infinite() {
            if value > 0.0 { "+Inf" } else { "-Inf" }.to_owned()
        } else {
            format!("{value}")
        };
        let _ = writeln!(self.0, " {v}");
    }

    /// A family with one sample per item.
    fn each<T>(
        &mut self,
        name: &str,
        kind: &str,
        help: &str,
        items: impl IntoIterator<Item = T>,
        mut sample: impl FnMut(&mut Self, T),
    ) {
        self.family(name, kind, help);
        for it in items {
            sample(self, it);
        }
    }
}

/// The exposition text of the run as the hub sees it now.
pub fn render(hub: &Hub) -> String {
    let status = hub.status();
    let s = hub.view();
    let cfg = &hub.config;
    let mut t = Text(String::with_capacity(8192));
    let transport = cfg.file.transport.to_string();
    t.each(
        "run_info",
        "gauge",
        "The run: id, phase, environment and transport (value 1).",
        [()],
        |t, ()| {
            t.sample(
                "run_info",
                &[
                    ("run_id", &status.run_id),
                    ("phase", &status.phase_name),
                    ("env", &cfg.file.env),
                    ("transport", &transport),
                ],
                1.0,
            )
        },
    );
    t.each(
        "phase_level",
        "gauge",
        "Priority level of the current phase (0 outside adapt/eval).",
        [()],
        |t, ()| t.sample("phase_level", &[], f64::from(status.level)),
    );
    t.each(
        "wall_seconds",
        "gauge",
        "Seconds since this coordinator session started.",
        [()],
        |t, ()| t.sample("wall_seconds", &[], status.wall_seconds),
    );
    let subtasks = &status.subtasks;
    t.each(
        "subtask_env_steps_total",
        "counter",
        "Environment steps whose data trained the subtask.",
        subtasks,
        |t, p| {
            t.sample(
                "subtask_env_steps_total",
                &[("subtask", &p.name), ("priority", &p.priority.to_string())],
                p.env_steps as f64,
            )
        },
    );
    t.each(
        "subtask_updates_total",
        "counter",
        "Gradient updates of the subtask's Q-function.",
        subtasks,
        |t, p| {
            t.sample(
                "subtask_updates_total",
                &[("subtask", &p.name), ("priority", &p.priority.to_string())],
                p.updates as f64,
            )
        },
    );
    t.each(
        "subtask_td_loss",
        "gauge",
        "Latest TD loss of the subtask's Q-function.",
        subtasks.iter().filter(|p| p.loss.is_some()),
        |t, p| {
            t.sample(
                "subtask_td_loss",
                &[("subtask", &p.name)],
                p.loss.unwrap_or_default(),
            )
        },
    );
    t.each(
        "subtask_frozen",
        "gauge",
        "1 when the subtask is no longer trained (a constraint).",
        subtasks,
        |t, p| {
            t.sample(
                "subtask_frozen",
                &[("subtask", &p.name)],
                f64::from(u8::from(p.frozen)),
            )
        },
    );
    t.each(
        "learner_updates_per_second",
        "gauge",
        "The learner's gradient steps per second.",
        [()],
        |t, ()| {
            t.sample(
                "learner_updates_per_second",
                &[],
                status.learner_updates_per_sec,
            )
        },
    );
    t.each(
        "env_steps_per_second",
        "gauge",
        "Environment steps per second over all actors.",
        [()],
        |t, ()| t.sample("env_steps_per_second", &[], status.env_steps_per_sec),
    );
    t.each(
        "replay_size",
        "gauge",
        "Transitions in the learner's replay buffer.",
        [()],
        |t, ()| t.sample("replay_size", &[], status.replay_size as f64),
    );
    t.each(
        "weights_version",
        "gauge",
        "Latest weights version the learner published.",
        [()],
        |t, ()| t.sample("weights_version", &[], status.weights_version as f64),
    );
    let report = s.learner_report.as_ref();
    t.each(
        "transport_phase_transitions_total",
        "counter",
        "Transitions the learner took in during the current training phase.",
        report,
        |t, r| {
            t.sample(
                "transport_phase_transitions_total",
                &[("phase", &r.phase_name)],
                r.phase_env_steps as f64,
            )
        },
    );
    t.each(
        "transport_rejected_batches_total",
        "counter",
        "Transition batches the learner refused (malformed, non-finite or beyond the limits).",
        [()],
        |t, ()| {
            t.sample(
                "transport_rejected_batches_total",
                &[],
                status.rejected_batches as f64,
            )
        },
    );
    let actors = &status.actors;
    let id = |a: &psqd_proto::v1::ActorStatus| a.actor_id.to_string();
    t.each(
        "actor_up",
        "gauge",
        "1 while the actor's heartbeats arrive within the timeout.",
        actors,
        |t, a| {
            t.sample(
                "actor_up",
                &[("actor", &id(a))],
                f64::from(u8::from(a.alive)),
            )
        },
    );
    t.each(
        "actor_env_steps_total",
        "counter",
        "Environment steps the actor took.",
        actors,
        |t, a| {
            t.sample(
                "actor_env_steps_total",
                &[("actor", &id(a))],
                a.env_steps as f64,
            )
        },
    );
    t.each(
        "actor_episodes_total",
        "counter",
        "Episodes the actor's current process finished.",
        actors,
        |t, a| {
            t.sample(
                "actor_episodes_total",
                &[("actor", &id(a))],
                a.episodes as f64,
            )
        },
    );
    t.each(
        "actor_weights_version",
        "gauge",
        "Weights version the actor acts with.",
        actors,
        |t, a| {
            t.sample(
                "actor_weights_version",
                &[("actor", &id(a))],
                a.weights_version as f64,
            )
        },
    );
    t.each(
        "actor_weights_lag",
        "gauge",
        "How many versions the actor's weights are behind the latest.",
        actors,
        |t, a| {
            t.sample(
                "actor_weights_lag",
                &[("actor", &id(a))],
                a.weights_lag as f64,
            )
        },
    );
    t.each(
        "actor_restarts_total",
        "counter",
        "Times the actor process was restarted.",
        actors,
        |t, a| {
            t.sample(
                "actor_restarts_total",
                &[("actor", &id(a))],
                f64::from(a.restarts),
            )
        },
    );
    t.each(
        "transport_actor_waiting",
        "gauge",
        "1 while the actor waits for the learner to take its batch (backpressure).",
        &s.actors,
        |t, (aid, a)| {
            t.sample(
                "transport_actor_waiting",
                &[("actor", &aid.to_string())],
                f64::from(u8::from(a.waiting_on_learner)),
            )
        },
    );
    t.each(
        "actor_episode_return",
        "gauge",
        "Mean return per subtask of the actor's latest training episodes.",
        &s.actors,
        |t, (aid, a)| {
            for (name, r) in cfg.spec.subtasks.iter().zip(&a.recent_returns) {
                t.sample(
                    "actor_episode_return",
                    &[("actor", &aid.to_string()), ("subtask", name)],
                    *r,
                );
            }
        },
    );
    let evals = &s.evals;
    t.each(
        "eval_episodes",
        "gauge",
        "Episodes of the evaluation.",
        evals,
        |t, e| t.sample("eval_episodes", &[("phase", &e.phase)], e.episodes as f64),
    );
    t.each(
        "eval_violation_episodes",
        "gauge",
        "Evaluation episodes in which the top-priority constraint was violated.",
        evals,
        |t, e| {
            t.sample(
                "eval_violation_episodes",
                &[("phase", &e.phase)],
                e.violation_episodes as f64,
            )
        },
    );
    t.each(
        "eval_violation_steps",
        "gauge",
        "Evaluation steps that violated the top-priority constraint.",
        evals,
        |t, e| {
            t.sample(
                "eval_violation_steps",
                &[("phase", &e.phase)],
                e.violation_steps as f64,
            )
        },
    );
    t.each(
        "eval_fallback_steps",
        "gauge",
        "Evaluation steps at which the constraints' indifference spaces had no action in common and the arbiter fell back to a lower level.",
        evals,
        |t, e| {
            t.sample(
                "eval_fallback_steps",
                &[("phase", &e.phase)],
                e.fallback_steps as f64,
            )
        },
    );
    t.each(
        "eval_success_episodes",
        "gauge",
        "Evaluation episodes that reached the level's goal.",
        evals,
        |t, e| {
            t.sample(
                "eval_success_episodes",
                &[("phase", &e.phase)],
                e.success_episodes as f64,
            )
        },
    );
    t.each(
        "eval_return",
        "gauge",
        "Mean return per subtask over the evaluation's episodes.",
        evals,
        |t, e| {
            for (name, r) in &e.returns.0 {
                t.sample("eval_return", &[("phase", &e.phase), ("subtask", name)], *r);
            }
        },
    );
    t.0
}

/// Reads one request head (up to 8 KiB, 5 s) and answers it: the metrics for `GET /metrics`,
/// 404 for any other path, 405 for any other method.
async fn answer(hub: Arc<Hub>, mut conn: tokio::net::TcpStream) -> std::io::Result<()> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 1024];
    let read = async {
        while !head.windows(4).any(|w| w == b"\r\n\r\n") && head.len() < 8192 {
            let n = conn.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            head.extend_from_slice(&buf[..n]);
        }
        std::io::Result::Ok(())
    };
    if tokio::time::timeout(Duration::from_secs(5), read)
        .await
        .is_err()
    {
        return Ok(());
    }
    let line = String::from_utf8_lossy(head.split(|&b| b == b'\r').next().unwrap_or_default())
        .into_owned();
    let mut parts = line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let path = path.split('?').next().unwrap_or("");
    let (status, kind, body) = match (method, path) {
        ("GET", "/metrics") => ("200 OK", CONTENT_TYPE, render(&hub)),
        ("GET", _) => (
            "404 Not Found",
            "text/plain",
            "only /metrics is served\n".to_owned(),
        ),
        _ => (
            "405 Method Not Allowed",
            "text/plain",
            "GET /metrics\n".to_owned(),
        ),
    };
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    conn.write_all(head.as_bytes()).await?;
    conn.write_all(body.as_bytes()).await?;
    conn.shutdown().await
}

/// First and longest wait after a failed `accept`.
const ACCEPT_BACKOFF_MIN: std::time::Duration = std::time::Duration::from_millis(10);
const ACCEPT_BACKOFF_MAX: std::time::Duration = std::time::Duration::from_secs(1);

/// Serves the metrics on `listener` until the task is dropped; at most 16 requests at a time.
pub async fn serve(hub: Arc<Hub>, listener: tokio::net::TcpListener) {
    let permits = Arc::new(tokio::sync::Semaphore::new(16));
    let mut backoff = ACCEPT_BACKOFF_MIN;
    loop {
        let conn = match listener.accept().await {
            Ok((conn, _)) => {
                backoff = ACCEPT_BACKOFF_MIN;
                conn
            }
            Err(e) => {
                // Out of file descriptors and the like: wait instead of spinning on the error.
                tracing::warn!(error = %e, "the metrics endpoint cannot accept; retrying in {backoff:?}");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(ACCEPT_BACKOFF_MAX);
                continue;
            }
        };
        let Ok(permit) = permits.clone().acquire_owned().await else {
            return;
        };
        let hub = hub.clone();
        tokio::spawn(async move {
            if let Err(e) = answer(hub, conn).await {
                tracing::debug!(error = %e, "a metrics request failed");
            }
            drop(permit);
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phase::RunState;
    use psqd_proto::v1 as pb;
    use psqd_run::Phase;
    use psqd_run::RunConfig;

    fn hub() -> Hub {
        let cfg = RunConfig::default_with(&[]).unwrap();
        Hub::new(
            "r1-2".into(),
            "tok".into(),
            cfg,
            "/tmp/run".into(),
            RunState {
                phase: Phase::Adapt(2),
                awaiting_checkpoint: false,
            },
        )
    }

    /// The value of the one sample of `series` whose line contains every one of `labels`.
    fn value(text: &str, series: &str, labels: &[&str]) -> f64 {
        let hits: Vec<&str> = text
            .lines()
            .filter(|l| {
                l.starts_with(&format!("psqd_{series}")) && labels.iter().all(|x| l.contains(x))
            })
            .collect();
        assert_eq!(hits.len(), 1, "{series} {labels:?} in\n{text}");
        hits[0].rsplit(' ').next().unwrap().parse().unwrap()
    }

    #[test]
    fn every_line_is_a_comment_or_a_well_formed_sample_of_a_declared_family() {
        let h = hub();
        let text = render(&h);
        let mut declared = std::collections::HashSet::new();
        for line in text.lines() {
            if let Some(rest) = line.strip_prefix("# TYPE ") {
                let mut it = rest.split(' ');
                declared.insert(it.next().unwrap().to_owned());
                assert!(matches!(it.next(), Some("gauge" | "counter")), "{line}");
            } else if !line.starts_with("# HELP ") {
                let name = line.split(['{', ' ']).next().unwrap();
                assert!(declared.contains(name), "{line}: no # TYPE before it");
                let v = line.rsplit(' ').next().unwrap();
                assert!(
                    v.parse::<f64>().is_ok() || ["NaN", "+Inf", "-Inf"].contains(&v),
                    "{line}"
                );
                assert_eq!(line.matches('"').count() % 2, 0, "{line}");
            }
        }
        assert!(text.ends_with('\n'));
        assert_eq!(value(&text, "phase_level", &[]), 2.0);
        assert_eq!(
            value(
                &text,
                "run_info",
                &["run_id=\"r1-2\"", "phase=\"adapt[2]\"", "transport=\"shm\""]
            ),
            1.0
        );
    }

    #[test]
    fn reports_of_the_learner_actors_and_evaluations_show_up_as_their_series() {
        let h = hub();
        {
            h.register_learner(7, "", None);
            h.learner_heartbeat(pb::LearnerReport {
                weights_version: 31,
                phase_name: "adapt[2]".into(),
                phase_env_steps: 1234,
                rejected_batches: 2,
                subtasks: vec![
                    pb::SubtaskProgress {
                        env_steps: 5000,
                        updates: 4000,
                        loss: Some(0.25),
                        ..Default::default()
                    },
                    pb::SubtaskProgress {
                        env_steps: 5000,
                        updates: 3000,
                        loss: None,
                        ..Default::default()
                    },
                    pb::SubtaskProgress::default(),
                ],
                ..Default::default()
            });
            h.record_eval(psqd_analysis::eval::EvalResult {
                phase: "zero_shot_eval".into(),
                level: 3,
                episodes: 110,
                violation_episodes: 3,
                success_episodes: 20,
                violation_steps: 4,
                returns: psqd_analysis::eval::Named(vec![
                    ("obstacle".into(), -0.5),
                    ("top_reach".into(), -30.0),
                    ("side_reach".into(), -40.0),
                ]),
                fixed_starts: Vec::new(),
                weights_version: 30,
                random_starts: 100,
                seed: 12345,
                fallback_steps: 7,
                fallback_episodes: 2,
                fallback_levels: Vec::new(),
            });
        }
        let (id, credential) = h.register_actor(None, 77, "host-a".into(), "").unwrap();
        h.actor_heartbeat(&pb::ActorReport {
            actor_id: id,
            actor_credential: credential.expose().to_owned(),
            env_steps: 900,
            episodes: 9,
            weights_version: 28,
            recent_returns: vec![-1.0, -50.0, -60.0],
            waiting_on_learner: true,
            ..Default::default()
        })
        .unwrap();
        let text = render(&h);
        assert_eq!(
            value(&text, "subtask_updates_total", &["subtask=\"obstacle\""]),
            4000.0
        );
        assert_eq!(
            value(&text, "subtask_td_loss", &["subtask=\"obstacle\""]),
            0.25
        );
        assert!(
            !text.contains("psqd_subtask_td_loss{subtask=\"top_reach\"}"),
            "no loss yet, no sample"
        );
        assert_eq!(value(&text, "weights_version", &[]), 31.0);
        assert_eq!(
            value(
                &text,
                "transport_phase_transitions_total",
                &["phase=\"adapt[2]\""]
            ),
            1234.0
        );
        assert_eq!(value(&text, "transport_rejected_batches_total", &[]), 2.0);
        let actor = format!("actor=\"{id}\"");
        assert_eq!(value(&text, "actor_env_steps_total", &[&actor]), 900.0);
        assert_eq!(value(&text, "actor_weights_lag", &[&actor]), 3.0);
        assert_eq!(value(&text, "transport_actor_waiting", &[&actor]), 1.0);
        assert_eq!(
            value(
                &text,
                "actor_episode_return",
                &[&actor, "subtask=\"top_reach\""]
            ),
            -50.0
        );
        assert_eq!(
            value(
                &text,
                "eval_violation_episodes",
                &["phase=\"zero_shot_eval\""]
            ),
            3.0
        );
        assert_eq!(
            value(
                &text,
                "eval_success_episodes",
                &["phase=\"zero_shot_eval\""]
            ),
            20.0
        );
        assert_eq!(
            value(&text, "eval_fallback_steps", &["phase=\"zero_shot_eval\""]),
            7.0
        );
        assert_eq!(
            value(
                &text,
                "eval_return",
                &["phase=\"zero_shot_eval\"", "subtask=\"side_reach\""]
            ),
            -40.0
        );
    }

    #[test]
    fn label_values_are_escaped() {
        assert_eq!(label("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
    }
}
