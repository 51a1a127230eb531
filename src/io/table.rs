//! Tables as Markdown (for report.md) and CSV (for further analysis), written atomically.
use std::path::Path;

use crate::io::atomic::write_bytes;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    pub headers: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl Table {
    pub fn new(headers: &[&str]) -> Table {
        Table {
            headers: headers.iter().map(|s| s.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    pub fn push(&mut self, row: Vec<String>) {
        assert_eq!(row.len(), self.headers.len(), "table row width");
        self.rows.push(row);
    }

    pub fn to_markdown(&self) -> String {
        let mut s = format!("| {} |\n", self.headers.join(" | "));
        s.push_str(&format!(
            "|{}|\n",
            self.headers
                .iter()
                .map(|_| "---")
                .collect::<Vec<_>>()
                .join("|")
        ));
        for r in &self.rows {
            s.push_str(&format!("| {} |\n", r.join(" | ")));
        }
        s
    }

    pub fn to_csv(&self) -> String {
        let mut w = csv::Writer::from_writer(Vec::new());
        w.write_record(&self.headers).expect("in-memory CSV");
        for r in &self.rows {
            w.write_record(r).expect("in-memory CSV");
        }
        String::from_utf8(w.into_inner().expect("in-memory CSV")).expect("UTF-8")
    }

    pub fn write_csv(&self, path: &Path) -> std::io::Result<()> {
        write_bytes(path, self.to_csv().as_bytes())
    }
}

/// `mean ± std` with the precision a return deserves.
pub fn pm(mean: f64, std: f64) -> String {
    if mean.is_finite() {
        format!("{mean:.1} ± {std:.1}")
    } else {
        "—".into()
    }
}

/// A number with 4 significant-looking decimals, or a dash.
pub fn num(x: f64) -> String {
    if !x.is_finite() {
        "—".into()
    } else if x.abs() >= 100.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.4}")
    }
}

pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    (
        m,
        (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markdown_and_csv_snapshots() {
        let mut t = Table::new(&["model", "ID MSE"]);
        t.push(vec!["beta-0".into(), num(0.12345)]);
        t.push(vec!["beta, 10".into(), num(f64::NAN)]);
        assert_eq!(
            t.to_markdown(),
            "| model | ID MSE |\n|---|---|\n| beta-0 | 0.1235 |\n| beta, 10 | — |\n"
        );
        assert_eq!(t.to_csv(), "model,ID MSE\nbeta-0,0.1235\n\"beta, 10\",—\n");
        assert_eq!(pm(5647.04, 74.0), "5647.0 ± 74.0");
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 1.0));
    }
}
