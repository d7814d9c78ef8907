//! Reads the CSV files runs write (plain comma-separated cells, one header line) and
//! turns a run's `episodes.csv` into the outcomes the metrics take.

use super::metrics::Outcome;
use anyhow::{Context, Result, bail};
use std::path::Path;

/// A CSV file: header and rows of cells.
#[derive(Debug, Clone, PartialEq)]
pub struct CsvTable {
    /// Column names.
    pub header: Vec<String>,
    /// Rows of cells, each as wide as the header.
    pub rows: Vec<Vec<String>>,
    /// Where it came from, for errors.
    pub origin: String,
}

impl CsvTable {
    /// Parses `text`; every row must have the header's width.
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let header: Vec<String> = lines
            .next()
            .with_context(|| format!("{origin}: empty"))?
            .split(',')
            .map(String::from)
            .collect();
        let mut rows = Vec::new();
        for (i, l) in lines.enumerate() {
            let cells: Vec<String> = l.split(',').map(String::from).collect();
            if cells.len() != header.len() {
                bail!(
                    "{origin}: row {} has {} cells, the header {}",
                    i + 1,
                    cells.len(),
                    header.len()
                );
            }
            rows.push(cells);
        }
        Ok(Self {
            header,
            rows,
            origin: origin.to_string(),
        })
    }

    /// Reads the file at `path`.
    pub fn read(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Index of column `name`.
    pub fn column(&self, name: &str) -> Result<usize> {
        self.header
            .iter()
            .position(|h| h == name)
            .with_context(|| format!("{}: no column {name:?}", self.origin))
    }

    /// Column `name` as numbers.
    pub fn numbers(&self, name: &str) -> Result<Vec<f64>> {
        let c = self.column(name)?;
        self.rows
            .iter()
            .enumerate()
            .map(|(i, r)| {
                r[c].parse().with_context(|| {
                    format!("{}: row {} column {name}: {:?}", self.origin, i + 1, r[c])
                })
            })
            .collect()
    }

    /// The episodes of a run's `episodes.csv`, in file order.
    pub fn outcomes(&self) -> Result<Vec<Outcome>> {
        let [ret, poured, spilled, target] =
            ["return", "poured", "spilled", "target"].map(|c| self.numbers(c));
        let (ret, poured, spilled, target) = (ret?, poured?, spilled?, target?);
        Ok((0..self.rows.len())
            .map(|i| Outcome {
                episode_return: ret[i],
                poured: poured[i],
                spilled: spilled[i],
                target: target[i],
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outcomes_come_from_the_named_columns() -> Result<()> {
        let t = CsvTable::parse(
            "episode,return,poured,spilled,target,pour_x\n0,-1.5,0.4,0.01,0.5,0.02\n1,-0.25,0.45,0.0,0.5,0.0\n",
            "e.csv",
        )?;
        let o = t.outcomes()?;
        assert_eq!(o.len(), 2);
        assert_eq!(
            o[0],
            Outcome {
                episode_return: -1.5,
                poured: 0.4,
                spilled: 0.01,
                target: 0.5
            }
        );
        assert_eq!(t.numbers("pour_x")?, vec![0.02, 0.0]);
        Ok(())
    }

    #[test]
    fn bad_files_are_refused_by_place() {
        let short = CsvTable::parse("a,b\n1\n", "s.csv").expect_err("short row");
        assert!(format!("{short:#}").contains("row 1"), "{short:#}");
        let t = CsvTable::parse("return,poured\nx,1\n", "n.csv").expect("parses");
        let err = format!("{:#}", t.outcomes().expect_err("not numbers"));
        assert!(err.contains("n.csv") && err.contains("return"), "{err}");
        let err = format!("{:#}", t.numbers("spilled").expect_err("missing"));
        assert!(err.contains("spilled"), "{err}");
    }
}
