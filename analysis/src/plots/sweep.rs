//! `sweep.png`: a swept key's effect over seeds. Left, the final evaluation's violation
//! episodes; right, the mean return of every lower-priority subtask; each as mean ± std over
//! seeds (bars) with every seed's own value (dots). The values sit at even spacing, labelled
//! with the values themselves, so that 0, 0.1 and 10 are all readable on one axis.

use super::canvas::{FONT, VIOLATION, drawing, render_png, strong, text};
use crate::sweep::rows::ValueRow;
use anyhow::{Result, bail};
use plotters::prelude::*;
use std::path::Path;

/// Draws `rows` (one per value, in `xs` order) to `path`.
pub fn draw(path: &Path, key: &str, xs: &[f64], rows: &[ValueRow]) -> Result<()> {
    if xs.len() != rows.len() || rows.is_empty() {
        bail!("{} values but {} aggregated rows", xs.len(), rows.len());
    }
    let labels: Vec<String> = xs.iter().map(|x| format!("{x}")).collect();
    let k = rows.len();
    let label = move |i: &f64| -> String {
        let j = i.round();
        if (i - j).abs() < 1e-6 && j >= 0.0 && (j as usize) < k {
            labels[j as usize].clone()
        } else {
            String::new()
        }
    };
    render_png(path, (1100, 460), |root| {
        let root = root.titled(
            &format!("{key}: final evaluation, mean ± std over seeds"),
            (FONT, 20),
        );
        let root = drawing("title", root)?;
        let (left, right) = root.split_horizontally(550);
        let x_range = -0.5..(k as f64 - 0.5);

        // Violation episodes.
        let per_seed = |r: &ValueRow| {
            r.violation_episodes
                .iter()
                .map(|&v| v as f64)
                .collect::<Vec<_>>()
        };
        let vmax = rows.iter().flat_map(per_seed).fold(1.0f64, f64::max);
        let mut chart = drawing(
            "violation axes",
            ChartBuilder::on(&left)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .caption("violation episodes", text(16.0))
                .build_cartesian_2d(x_range.clone(), 0.0..vmax * 1.15),
        )?;
        drawing(
            "violation mesh",
            chart
                .configure_mesh()
                .x_labels(k)
                .x_label_formatter(&label)
                .x_desc(key)
                .y_desc("episodes with a violation")
                .label_style(text(12.0))
                .draw(),
        )?;
        for (i, r) in rows.iter().enumerate() {
            let m = r.violation_episodes_stats;
            let x = i as f64;
            drawing(
                "violation bar",
                chart.draw_series(error_bar(
                    x,
                    (m.mean - m.std).max(0.0),
                    m.mean,
                    m.mean + m.std,
                    0.08,
                    VIOLATION,
                )),
            )?;
            drawing(
                "violation seeds",
                chart.draw_series(
                    per_seed(r)
                        .into_iter()
                        .map(|v| Circle::new((x + 0.12, v), 3, VIOLATION.mix(0.5).filled())),
                ),
            )?;
        }

        // Lower-priority returns.
        let names: Vec<String> = rows[0]
            .returns
            .iter()
            .skip(1)
            .map(|(n, _)| n.clone())
            .collect();
        let vals: Vec<f64> = rows
            .iter()
            .flat_map(|r| {
                r.returns
                    .iter()
                    .skip(1)
                    .flat_map(|(_, m)| [m.mean - m.std, m.mean + m.std])
            })
            .filter(|v| v.is_finite())
            .collect();
        let lo = vals.iter().copied().fold(0.0f64, f64::min);
        let hi = vals.iter().copied().fold(f64::MIN, f64::max).max(0.0);
        let pad = ((hi - lo) * 0.08).max(1.0);
        let mut chart = drawing(
            "return axes",
            ChartBuilder::on(&right)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .caption("lower-priority returns", text(16.0))
                .build_cartesian_2d(x_range, (lo - pad)..(hi + pad)),
        )?;
        drawing(
            "return mesh",
            chart
                .configure_mesh()
                .x_labels(k)
                .x_label_formatter(&label)
                .x_desc(key)
                .y_desc("mean episode return")
                .label_style(text(12.0))
                .draw(),
        )?;
        for (j, name) in names.iter().enumerate() {
            let c = strong(j);
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .enumerate()
                .filter_map(|(i, r)| {
                    r.returns
                        .get(j + 1)
                        .map(|(_, m)| (i as f64 + 0.08 * j as f64, m.mean))
                })
                .collect();
            drawing(
                "return line",
                chart.draw_series(LineSeries::new(pts.clone(), c.stroke_width(2))),
            )?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], c.stroke_width(2)));
            drawing(
                "return bars",
                chart.draw_series(rows.iter().enumerate().flat_map(|(i, r)| {
                    r.returns.get(j + 1).into_iter().flat_map(move |(_, m)| {
                        error_bar(
                            i as f64 + 0.08 * j as f64,
                            m.mean - m.std,
                            m.mean,
                            m.mean + m.std,
                            0.06,
                            c,
                        )
                    })
                })),
            )?;
        }
        drawing(
            "legend",
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(text(12.0))
                .position(SeriesLabelPosition::LowerRight)
                .draw(),
        )?;
        Ok(())
    })
}

/// A vertical bar from `lo` to `hi` at `x` with caps `cap` wide and a dot at `mid`.
fn error_bar<'b>(
    x: f64,
    lo: f64,
    mid: f64,
    hi: f64,
    cap: f64,
    c: RGBColor,
) -> Vec<DynElement<'static, BitMapBackend<'b>, (f64, f64)>> {
    let line = |pts: Vec<(f64, f64)>| PathElement::new(pts, c.stroke_width(2)).into_dyn();
    vec![
        line(vec![(x, lo), (x, hi)]),
        line(vec![(x - cap, lo), (x + cap, lo)]),
        line(vec![(x - cap, hi), (x + cap, hi)]),
        Circle::new((x, mid), 4, c.filled()).into_dyn(),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plots::canvas::testing::{assert_picture, temp_dir};
    use crate::sweep::rows::MeanStd;

    #[test]
    fn draws_violations_and_returns_against_the_values() {
        let row = |v: &str, viol: Vec<u64>, side: f64| ValueRow {
            value: Some(v.into()),
            phase: "final_eval".into(),
            seeds: vec![0, 1],
            success_episodes: vec![100, 99],
            episodes: vec![110, 110],
            wall_seconds: vec![90.0, 95.0],
            violation_episodes_stats: MeanStd::of(
                &viol.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            ),
            violation_episodes: viol,
            returns: vec![
                (
                    "obstacle".into(),
                    MeanStd {
                        mean: -1.0,
                        std: 0.1,
                    },
                ),
                (
                    "top_reach".into(),
                    MeanStd {
                        mean: -20.0,
                        std: 2.0,
                    },
                ),
                (
                    "side_reach".into(),
                    MeanStd {
                        mean: side,
                        std: 3.0,
                    },
                ),
            ],
        };
        let rows = [
            row("0", vec![0, 0], -60.0),
            row("1", vec![0, 1], -40.0),
            row("10", vec![5, 9], -25.0),
        ];
        let dir = temp_dir("sweep");
        let path = dir.join("sweep.png");
        draw(&path, "subtasks.obstacle.epsilon", &[0.0, 1.0, 10.0], &rows).unwrap();
        assert_picture(&path, (1000, 400), 20);
        assert!(
            draw(&path, "k", &[0.0], &rows).is_err(),
            "values and rows must match"
        );
    }
}
