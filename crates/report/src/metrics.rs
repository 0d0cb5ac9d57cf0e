//! `metrics.json` (and the other JSON results of a run folder) flattened to named entries, for the
//! report's metrics table and for `s3slam compare`. Nested objects become dotted
//! names (`timings.mapping_s`); lists of records are counted (`tracking.len`), except the scene
//! box corners, which are compared per coordinate (`scene_box_min[0]`).

use serde_json::Value;

/// One flattened entry of a JSON object.
#[derive(Clone, Debug, PartialEq)]
pub enum Entry {
    /// A number.
    Number(f64),
    /// `null` (how serde writes `None`, NaN and ±∞).
    Null,
    /// A boolean.
    Bool(bool),
    /// A string.
    Text(String),
    /// A list of numbers (shown inline).
    Numbers(Vec<f64>),
    /// A list of other values (records), by length.
    List(usize),
}

/// Whether a list under `key` is a fixed-size vector (compared per coordinate) rather than a list
/// whose length is what matters.
fn is_vector(key: &str, len: usize) -> bool {
    key.contains("box") && len == 3
}

/// Flattens an object to `(dotted name, entry)` in the file's key order (serde_json sorts keys).
pub fn flatten(v: &Value) -> Vec<(String, Entry)> {
    let mut out = Vec::new();
    flatten_into(v, "", &mut out);
    out
}

fn flatten_into(v: &Value, prefix: &str, out: &mut Vec<(String, Entry)>) {
    let Some(obj) = v.as_object() else { return };
    for (k, v) in obj {
        let name = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            Value::Object(_) => flatten_into(v, &name, out),
            Value::Number(n) => out.push((name, n.as_f64().map_or(Entry::Null, Entry::Number))),
            Value::Null => out.push((name, Entry::Null)),
            Value::Bool(b) => out.push((name, Entry::Bool(*b))),
            Value::String(s) => out.push((name, Entry::Text(s.clone()))),
            Value::Array(items) if !items.is_empty() && items.iter().all(Value::is_number) => {
                out.push((name, Entry::Numbers(items.iter().filter_map(Value::as_f64).collect())))
            }
            Value::Array(items) => out.push((name, Entry::List(items.len()))),
        }
    }
}

/// Named numeric metrics (`None`: null or absent).
pub type NumericMetrics = Vec<(String, Option<f64>)>;

/// The numeric metrics of an object: numbers, nulls (as `None`), list lengths as `name.len`, and
/// the scene box corners per coordinate. Booleans and strings are left out.
pub fn numeric(v: &Value, prefix: &str) -> NumericMetrics {
    let mut out = Vec::new();
    for (name, e) in flatten(v) {
        let name = format!("{prefix}{name}");
        match e {
            Entry::Number(x) => out.push((name, Some(x))),
            Entry::Null => out.push((name, None)),
            Entry::Numbers(xs) if is_vector(&name, xs.len()) => {
                out.extend(xs.iter().enumerate().map(|(i, &x)| (format!("{name}[{i}]"), Some(x))))
            }
            Entry::Numbers(xs) => out.push((format!("{name}.len"), Some(xs.len() as f64))),
            Entry::List(n) => out.push((format!("{name}.len"), Some(n as f64))),
            Entry::Bool(_) | Entry::Text(_) => {}
        }
    }
    out
}

/// A number for tables: integers as such, else 4 significant digits (scientific when very small or
/// large).
pub fn fmt_num(x: f64) -> String {
    if !x.is_finite() {
        return format!("{x}");
    }
    if x == x.round() && x.abs() < 1e15 {
        return format!("{x:.0}");
    }
    let a = x.abs();
    if !(1e-3..1e6).contains(&a) {
        return format!("{x:.3e}");
    }
    let decimals = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
    format!("{x:.decimals$}")
}

/// A value for the report, with the unit its name carries (`_m`, `_s`, `_bytes`, …).
pub fn fmt_entry(name: &str, e: &Entry) -> String {
    match e {
        Entry::Number(x) => fmt_with_unit(name, *x),
        Entry::Null => "—".into(),
        Entry::Bool(b) => b.to_string(),
        // As code: dataset names like `synthetic:<procedural>` would otherwise read as HTML.
        Entry::Text(s) => format!("`{}`", s.replace('`', "'").replace('|', "\\|")),
        Entry::Numbers(xs) if xs.len() <= 6 => {
            format!("[{}]", xs.iter().map(|&x| fmt_num(x)).collect::<Vec<_>>().join(", "))
        }
        Entry::Numbers(xs) => format!(
            "{} values: [{}, …]",
            xs.len(),
            xs.iter().take(6).map(|&x| fmt_num(x)).collect::<Vec<_>>().join(", ")
        ),
        Entry::List(n) => format!("{n} records"),
    }
}

fn fmt_with_unit(name: &str, x: f64) -> String {
    let leaf = name.rsplit('.').next().unwrap_or(name);
    if leaf.ends_with("_bytes") || (name.starts_with("memory.") && !name.ends_with(".len")) {
        format!("{} ({:.1} MB)", fmt_num(x), x / 1e6)
    } else if leaf.ends_with("_m") {
        if x.abs() < 1.0 { format!("{} m ({:.2} cm)", fmt_num(x), 100.0 * x) } else { format!("{} m", fmt_num(x)) }
    } else if leaf.ends_with("_s") || name.starts_with("model_timings.") {
        format!("{} s", fmt_num(x))
    } else if leaf.ends_with("_cm") {
        format!("{} cm", fmt_num(x))
    } else if leaf.ends_with("_pct") {
        format!("{} %", fmt_num(x))
    } else if leaf.ends_with("_db") {
        format!("{} dB", fmt_num(x))
    } else if leaf.ends_with("_deg") {
        format!("{} °", fmt_num(x))
    } else {
        fmt_num(x)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn flatten_and_numeric_by_hand() {
        let v = serde_json::json!({
            "frames": 3,
            "ate_rmse_m": null,
            "dataset": "x",
            "gt_poses": false,
            "timings": {"io_s": 0.5, "total_s": 2.0},
            "scene_box_min": [-1.0, -2.0, -3.0],
            "skipped_frames": [0, 1, 2],
            "tracking": [{"frame": 1}, {"frame": 2}],
        });
        let f = flatten(&v);
        let names: Vec<&str> = f.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "ate_rmse_m",
                "dataset",
                "frames",
                "gt_poses",
                "scene_box_min",
                "skipped_frames",
                "timings.io_s",
                "timings.total_s",
                "tracking"
            ]
        );
        let n = numeric(&v, "");
        let want: Vec<(String, Option<f64>)> = vec![
            ("ate_rmse_m".into(), None),
            ("frames".into(), Some(3.0)),
            ("scene_box_min[0]".into(), Some(-1.0)),
            ("scene_box_min[1]".into(), Some(-2.0)),
            ("scene_box_min[2]".into(), Some(-3.0)),
            ("skipped_frames.len".into(), Some(3.0)),
            ("timings.io_s".into(), Some(0.5)),
            ("timings.total_s".into(), Some(2.0)),
            ("tracking.len".into(), Some(2.0)),
        ];
        assert_eq!(n, want);
    }

    #[test]
    fn numbers_are_formatted_readably() {
        assert_eq!(fmt_num(3.0), "3");
        assert_eq!(fmt_num(0.004812), "0.004812");
        assert_eq!(fmt_num(2.34567), "2.346");
        assert_eq!(fmt_num(1234.5678), "1235");
        assert_eq!(fmt_num(1.5e-5), "1.500e-5");
        assert_eq!(fmt_with_unit("ate_rmse_m", 0.0048), "0.004800 m (0.48 cm)");
        assert_eq!(fmt_with_unit("param_bytes", 40_534_016.0), "40534016 (40.5 MB)");
        assert_eq!(fmt_with_unit("timings.io_s", 0.25), "0.2500 s");
        assert_eq!(fmt_entry("tracking", &Entry::List(4)), "4 records");
    }
}
