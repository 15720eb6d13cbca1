//! The one reader of the CSV tables zfocus takes as input: calibration z tables
//! ([`crate::calibrate::ZTable`]), `fuse`'s recorded measurements
//! ([`crate::replay::read_measurements`]) and the ground-truth sidecars beside frames
//! ([`crate::frames::Sidecar`]).
//!
//! A table is a header row and then rows of the same width (RFC 4180 quoting, through the
//! `csv` crate; cells are trimmed; blank lines are skipped). Every error carries the
//! 1-based line of the file it is about, so each reader can name the file and the line.
//! This module owns the syntax only; what the columns mean is each reader's.

use std::path::Path;

use thiserror::Error;

/// Why a table could not be read; the line is 1-based.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum TableError {
    /// The file could not be read (missing, a fifo, too large, ...).
    #[error("cannot read: {0}")]
    Read(String),
    /// Nothing but blank lines.
    #[error("the file is empty")]
    Empty,
    /// A line the CSV syntax does not allow.
    #[error("line {line}: {detail}")]
    Syntax {
        /// Line of the file.
        line: u64,
        /// What is wrong.
        detail: String,
    },
    /// A row whose width differs from the header's.
    #[error("line {line}: {fields} fields, the header has {header}")]
    Width {
        /// Line of the file.
        line: u64,
        /// Fields in the row.
        fields: usize,
        /// Fields in the header.
        header: usize,
    },
}

/// One row after the header: its cells (trimmed) and its line in the file.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    line: u64,
    cells: Vec<String>,
}

impl Row {
    /// 1-based line of the file the row starts on.
    pub fn line(&self) -> u64 {
        self.line
    }

    /// The cell in column `i` (every row is as wide as the header).
    pub fn cell(&self, i: usize) -> &str {
        &self.cells[i]
    }

    /// The cell in column `i` as a finite number, or a message naming the column `name`
    /// and the value (without the line: the caller's error adds it).
    pub fn number(&self, i: usize, name: &str) -> Result<f64, String> {
        let c = self.cell(i);
        match c.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(v) => Err(format!("{name} = {v} is not finite")),
            Err(_) => Err(format!("{name} = {c:?} is not a number")),
        }
    }
}

/// The 1-based line a record starts on. The `csv` crate's position is where the previous
/// record ended, before the blank lines it skipped; count those.
fn line_of(text: &str, p: &csv::Position) -> u64 {
    let rest = text.as_bytes().get(p.byte() as usize..).unwrap_or_default();
    let blank = rest
        .iter()
        .take_while(|b| matches!(b, b'\n' | b'\r'))
        .filter(|b| **b == b'\n')
        .count();
    p.line() + blank as u64
}

/// A CSV table: the header's names and the rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    header: Vec<String>,
    header_line: u64,
    rows: Vec<Row>,
}

impl Table {
    /// Reads the table at `path` (through [`crate::infile::read_text`]: no fifo, no device,
    /// a size budget).
    pub fn read(path: &Path) -> Result<Table, TableError> {
        let text = crate::infile::read_text(path).map_err(|e| TableError::Read(e.to_string()))?;
        Table::parse(&text)
    }

    /// Parses `text`: the first non-blank line is the header; every later row must have
    /// the header's width.
    pub fn parse(text: &str) -> Result<Table, TableError> {
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .trim(csv::Trim::All)
            .from_reader(text.as_bytes());
        let mut header: Option<(Vec<String>, u64)> = None;
        let mut rows = Vec::new();
        for record in reader.records() {
            let record = record.map_err(|e| TableError::Syntax {
                line: e.position().map_or(0, |p| line_of(text, p)),
                detail: match e.kind() {
                    csv::ErrorKind::Utf8 { err, .. } => format!("not UTF-8 ({err})"),
                    _ => e.to_string(),
                },
            })?;
            let line = record.position().map_or(0, |p| line_of(text, p));
            // A line of spaces is one empty cell after trimming: blank.
            if record.iter().all(str::is_empty) {
                continue;
            }
            let cells: Vec<String> = record.iter().map(str::to_owned).collect();
            match &header {
                None => header = Some((cells, line)),
                Some((h, _)) => {
                    if cells.len() != h.len() {
                        return Err(TableError::Width {
                            line,
                            fields: cells.len(),
                            header: h.len(),
                        });
                    }
                    rows.push(Row { line, cells });
                }
            }
        }
        let (header, header_line) = header.ok_or(TableError::Empty)?;
        Ok(Table {
            header,
            header_line,
            rows,
        })
    }

    /// The header's names.
    pub fn header(&self) -> &[String] {
        &self.header
    }

    /// The header as it would be written, for messages: `"a,b,c"`.
    pub fn header_text(&self) -> String {
        self.header.join(",")
    }

    /// The 1-based line of the header.
    pub fn header_line(&self) -> u64 {
        self.header_line
    }

    /// The column named `name`, if any.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| h == name)
    }

    /// The rows after the header, in file order.
    pub fn rows(&self) -> &[Row] {
        &self.rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_keep_their_lines_and_quoted_commas() {
        let text = "\n frame , file\r\n0,\"a,b.png\"\n\n   \n1,\"say \"\"hi\"\"\"\n\n\n2,x";
        let t = Table::parse(text).unwrap();
        assert_eq!(t.header(), ["frame", "file"]);
        assert_eq!(t.header_line(), 2);
        assert_eq!(t.column("file"), Some(1));
        assert_eq!(t.column("none"), None);
        let lines: Vec<u64> = t.rows().iter().map(Row::line).collect();
        assert_eq!(lines, [3, 6, 9]);
        assert_eq!(t.rows()[0].cell(1), "a,b.png");
        assert_eq!(t.rows()[1].cell(1), "say \"hi\"");
        assert_eq!(t.rows()[2].cell(1), "x");
    }

    #[test]
    fn numbers_are_finite_or_named() {
        let t = Table::parse("z\n1.5\nabc\ninf\n").unwrap();
        assert_eq!(t.rows()[0].number(0, "z"), Ok(1.5));
        assert_eq!(
            t.rows()[1].number(0, "z").unwrap_err(),
            "z = \"abc\" is not a number"
        );
        assert_eq!(
            t.rows()[2].number(0, "z").unwrap_err(),
            "z = inf is not finite"
        );
    }

    #[test]
    fn bad_tables_name_the_line() {
        assert_eq!(Table::parse(""), Err(TableError::Empty));
        assert_eq!(Table::parse(" \n\n"), Err(TableError::Empty));
        let e = Table::parse("a,b\n1,2\n\n\n3\n").unwrap_err();
        assert_eq!(e.to_string(), "line 5: 1 fields, the header has 2");
        let e = Table::read(Path::new("/nonexistent/zfocus.csv")).unwrap_err();
        assert!(matches!(e, TableError::Read(_)), "{e:?}");
    }
}
