//! `report.md`: the run's headline numbers, the plots and the mosaic embedded as
//! images, the rendered-view metrics, and a table of every metric in `metrics.json` (and of the
//! evaluation files the run folder holds), in a fixed layout so that two reports read side by side.

use crate::metrics::{Entry, flatten, fmt_entry};
use crate::mosaic::ViewMetrics;
use serde_json::Value;
use std::fmt::Write;

/// What the report shows besides the metrics.
pub struct MarkdownInput<'a> {
    /// The run folder, as given.
    pub run_dir: &'a str,
    /// `metrics.json`.
    pub metrics: &'a Value,
    /// Other results in the folder: (file name, contents).
    pub extras: &'a [(String, Value)],
    /// How the trajectory plots chose their axes.
    pub axes_how: &'a str,
    /// The trajectory plots were drawn against ground truth.
    pub has_gt: bool,
    /// The mosaic image, if drawn.
    pub mosaic: Option<&'a str>,
    /// Per-keyframe image metrics of the mosaic.
    pub views: &'a [ViewMetrics],
    /// Things the reader should know (missing inputs, skipped parts).
    pub notes: &'a [String],
}

fn metric_rows(out: &mut String, v: &Value) {
    out.push_str("| metric | value |\n|---|---|\n");
    for (name, e) in flatten(v) {
        let value = match (&e, name.as_str()) {
            (Entry::List(n), "tracking") => format!("{n} records (tracking losses, plotted above)"),
            (Entry::List(n), "frame_times") => format!("{n} records (per-frame times, plotted above)"),
            (Entry::List(n), "flagged") => format!("{n} records (flagged frames, marked above)"),
            _ => fmt_entry(&name, &e),
        };
        let _ = writeln!(out, "| `{name}` | {value} |");
    }
}

fn num(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

/// The markdown text.
pub fn render_markdown(input: &MarkdownInput<'_>) -> String {
    let m = input.metrics;
    let mut out = String::new();
    let dataset = m.get("dataset").and_then(Value::as_str).unwrap_or("(unknown dataset)");
    let _ = writeln!(out, "# s3slam run report\n");
    let _ = writeln!(out, "Run folder `{}`, dataset `{dataset}`.\n", input.run_dir);
    let mut headline = Vec::new();
    if let Some(f) = num(m, "frames") {
        headline.push(format!("**{f} frames**"));
    }
    if let Some(k) = num(m, "keyframes") {
        headline.push(format!("{k} keyframes"));
    }
    match num(m, "ate_rmse_m") {
        Some(a) => headline.push(format!("**ATE RMSE {:.2} cm**", 100.0 * a)),
        None => headline.push("no ATE (no ground truth)".into()),
    }
    if let Some(t) = num(m, "time_per_frame_s") {
        headline.push(format!("{t:.3} s per frame"));
    }
    if let Some(n) = num(m, "n_flagged") {
        headline.push(format!("{n} flagged frames"));
    }
    let _ = writeln!(out, "{}.\n", headline.join(", "));
    let _ = writeln!(out, "Compare with another run: `s3slam compare {} OTHER_RUN`.\n", input.run_dir);

    out.push_str("## Trajectory\n\n");
    if input.has_gt {
        out.push_str(
            "Estimate after the ATE alignment (Horn, no scale) against the ground truth (grey), coloured by the \
             per-frame ATE error; triangles are keyframes, the red dot the start.\n\n",
        );
    } else {
        out.push_str("No ground truth: the estimate alone; triangles are keyframes, the red dot the start.\n\n");
    }
    let _ = writeln!(out, "Axes: {}.\n", input.axes_how);
    out.push_str("![Trajectory, top-down](trajectory_top.png)\n\n![Trajectory, side view](trajectory_side.png)\n\n");
    out.push_str("## ATE error and tracking loss over frames\n\n![ATE error and tracking loss](errors.png)\n\n");
    out.push_str("## Per-frame time\n\n![Per-frame time](timings.png)\n\n");

    out.push_str("## Rendered vs input keyframes\n\n");
    match input.mosaic {
        Some(file) => {
            let _ = writeln!(
                out,
                "The saved field rendered at each keyframe's refined pose, beside the input frame.\n\n![Rendered vs input]({file})\n"
            );
            out.push_str("| keyframe | frame | resolution | PSNR | depth L1 |\n|---|---|---|---|---|\n");
            for v in input.views {
                let p = v.psnr_db.map_or("—".to_string(), |p| format!("{p:.2} dB"));
                let d = v.depth_l1_m.map_or("—".to_string(), |d| format!("{:.2} cm", 100.0 * d));
                let _ = writeln!(out, "| {} | {} | {}x{} | {p} | {d} |", v.keyframe, v.frame, v.width, v.height);
            }
            out.push('\n');
        }
        None => out.push_str("Not drawn (see the notes below).\n\n"),
    }

    out.push_str("## Metrics (`metrics.json`)\n\n");
    metric_rows(&mut out, m);
    for (file, v) in input.extras {
        let _ = writeln!(out, "\n## Evaluation (`{file}`)\n");
        metric_rows(&mut out, v);
    }
    if !input.notes.is_empty() {
        out.push_str("\n## Notes\n\n");
        for n in input.notes {
            let _ = writeln!(out, "- {n}");
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn every_metric_is_named() {
        let m = serde_json::json!({"dataset": "d", "frames": 2, "ate_rmse_m": 0.01, "timings": {"io_s": 1.0},
            "tracking": [], "scene_box_min": [0, 0, 0]});
        let extras = vec![("demo_eval.json".to_string(), serde_json::json!({"mesh": {"acc_cm": 2.0}}))];
        let views =
            vec![ViewMetrics { keyframe: 0, frame: 0, width: 4, height: 3, psnr_db: Some(20.0), depth_l1_m: None }];
        let md = render_markdown(&MarkdownInput {
            run_dir: "runs/x",
            metrics: &m,
            extras: &extras,
            axes_how: "up from the mean camera orientation: z is up",
            has_gt: true,
            mosaic: Some("mosaic.png"),
            views: &views,
            notes: &["a note".to_string()],
        });
        for name in [
            "`dataset`",
            "`frames`",
            "`ate_rmse_m`",
            "`timings.io_s`",
            "`tracking`",
            "`scene_box_min`",
            "`mesh.acc_cm`",
        ] {
            assert!(md.contains(name), "{name} missing:\n{md}");
        }
        assert!(md.contains("**ATE RMSE 1.00 cm**"));
        assert!(md.contains("| 0 | 0 | 4x3 | 20.00 dB | — |"));
        assert!(md.contains("- a note"));
        assert!(md.contains("![Rendered vs input](mosaic.png)"));
    }
}
