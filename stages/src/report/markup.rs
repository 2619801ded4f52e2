//! A table of cells (numbers, text, the best per column in bold) as Markdown, CSV and LaTeX.

/// A table: header and rows of cells (None = missing), plus which columns get a bold best.
pub struct Table {
    pub title: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<Cell>>,
    pub notes: Vec<String>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Cell {
    Text(String),
    /// A number, its formatted text, and whether it is the column's best.
    Number {
        value: f64,
        text: String,
        best: bool,
    },
    Missing,
}

impl Cell {
    pub(super) fn plain(&self) -> String {
        match self {
            Cell::Text(t) => t.clone(),
            Cell::Number { text, .. } => text.clone(),
            Cell::Missing => "—".into(),
        }
    }
}

pub(super) fn number(value: Option<f64>, decimals: usize) -> Cell {
    match value {
        Some(v) if v.is_infinite() => {
            Cell::Number { value: v, text: if v > 0.0 { "inf".into() } else { "-inf".into() }, best: false }
        }
        Some(v) if v.is_finite() => Cell::Number { value: v, text: format!("{v:.decimals$}"), best: false },
        _ => Cell::Missing,
    }
}

/// Marks the best number of each listed column (`true`: higher is better).
pub(super) fn mark_best(rows: &mut [Vec<Cell>], columns: &[(usize, bool)]) {
    for &(c, higher) in columns {
        let values: Vec<f64> = rows
            .iter()
            .filter_map(|r| if let Cell::Number { value, .. } = r[c] { Some(value) } else { None })
            .collect();
        if values.len() < 2 {
            continue;
        }
        let best = values.iter().copied().fold(if higher { f64::NEG_INFINITY } else { f64::INFINITY }, |a, b| {
            if higher {
                a.max(b)
            } else {
                a.min(b)
            }
        });
        for r in rows.iter_mut() {
            if let Cell::Number { value, best: b, .. } = &mut r[c] {
                *b = *value == best;
            }
        }
    }
}

impl Table {
    pub fn markdown(&self) -> String {
        let mut out = format!(
            "**{}**\n\n| {} |\n|{}|\n",
            self.title,
            self.header.join(" | "),
            self.header.iter().map(|_| "---").collect::<Vec<_>>().join("|")
        );
        for row in &self.rows {
            let cells: Vec<String> = row
                .iter()
                .map(|c| if let Cell::Number { text, best: true, .. } = c { format!("**{text}**") } else { c.plain() })
                .collect();
            out.push_str(&format!("| {} |\n", cells.join(" | ")));
        }
        for n in &self.notes {
            out.push_str(&format!("\n{n}\n"));
        }
        out
    }

    pub fn csv(&self) -> String {
        let quote = |s: &str| {
            if s.contains([',', '"', '\n']) {
                format!("\"{}\"", s.replace('"', "\"\""))
            } else {
                s.to_string()
            }
        };
        let mut out = self.header.iter().map(|h| quote(h)).collect::<Vec<_>>().join(",") + "\n";
        for row in &self.rows {
            out.push_str(
                &(row
                    .iter()
                    .map(|c| if *c == Cell::Missing { String::new() } else { quote(&c.plain()) })
                    .collect::<Vec<_>>()
                    .join(",")
                    + "\n"),
            );
        }
        out
    }

    pub fn latex(&self) -> String {
        let escape = |s: &str| {
            s.replace('\\', "\\textbackslash{}")
                .replace('_', "\\_")
                .replace('%', "\\%")
                .replace('&', "\\&")
                .replace('#', "\\#")
                .replace('↑', "$\\uparrow$")
                .replace('↓', "$\\downarrow$")
                .replace('—', "--")
        };
        let mut out = format!(
            "% {}\n\\begin{{tabular}}{{l{}}}\n\\toprule\n",
            self.title,
            "c".repeat(self.header.len().saturating_sub(1))
        );
        out.push_str(&(self.header.iter().map(|h| escape(h)).collect::<Vec<_>>().join(" & ") + " \\\\\n\\midrule\n"));
        for row in &self.rows {
            let cells: Vec<String> = row
                .iter()
                .map(|c| {
                    if let Cell::Number { text, best: true, .. } = c {
                        format!("\\textbf{{{}}}", escape(text))
                    } else {
                        escape(&c.plain())
                    }
                })
                .collect();
            out.push_str(&(cells.join(" & ") + " \\\\\n"));
        }
        out.push_str("\\bottomrule\n\\end{tabular}\n");
        out
    }

    pub(super) fn html(&self) -> String {
        let esc = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
        let mut out = format!(
            "<h2>{}</h2>\n<table>\n<tr>{}</tr>\n",
            esc(&self.title),
            self.header.iter().map(|h| format!("<th>{}</th>", esc(h))).collect::<String>()
        );
        for row in &self.rows {
            out.push_str("<tr>");
            for c in row {
                match c {
                    Cell::Number { text, best: true, .. } => out.push_str(&format!("<td><b>{}</b></td>", esc(text))),
                    other => out.push_str(&format!("<td>{}</td>", esc(&other.plain()))),
                }
            }
            out.push_str("</tr>\n");
        }
        out.push_str("</table>\n");
        for n in &self.notes {
            out.push_str(&format!("<p>{}</p>\n", esc(n)));
        }
        out
    }
}
