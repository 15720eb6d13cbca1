//! Which focus measures become GP inputs.
//!
//! Paper 1 ("Depth Estimation for Microplatform"): offline, more metrics
//! improve accuracy; online, two suffice, and "the two features with higher
//! variance are chosen", the variance taken after the `[0, 1]` normalisation.
//! [`FeatureChoice`] offers all features, a named list, or that rule.
//!
//! This module owns the choice only: it reads feature columns and names, and
//! must not scale, fit or compute focus measures.

use std::str::FromStr;

use super::{check_rows, GprError};

/// How to choose the input features.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FeatureChoice {
    /// Every feature, in the given order.
    All,
    /// These features, in this order.
    Named(Vec<String>),
    /// Paper 1's rule: the `k` features (2 in the paper) with the highest
    /// variance after min-max scaling, in their original order. Constant
    /// features have variance zero and are never chosen.
    HighestVariance(usize),
}

impl Default for FeatureChoice {
    /// Paper 1's rule with two features.
    fn default() -> Self {
        FeatureChoice::HighestVariance(2)
    }
}

impl FromStr for FeatureChoice {
    type Err = GprError;

    /// `auto` (two highest-variance features), `all`, or a comma-separated
    /// list of names (`entropy,tenengrad`).
    fn from_str(s: &str) -> Result<Self, GprError> {
        match s.trim() {
            "auto" => Ok(FeatureChoice::HighestVariance(2)),
            "all" => Ok(FeatureChoice::All),
            list => {
                let names: Vec<String> = list
                    .split(',')
                    .map(|n| n.trim().to_string())
                    .filter(|n| !n.is_empty())
                    .collect();
                if names.is_empty() {
                    return Err(GprError::InvalidOption(format!(
                        "feature choice {s:?}: expected auto, all or a comma-separated list of names"
                    )));
                }
                Ok(FeatureChoice::Named(names))
            }
        }
    }
}

impl FeatureChoice {
    /// Column indices chosen from `rows`, whose columns are named `names`.
    pub fn choose<R: AsRef<[f64]>>(
        &self,
        names: &[String],
        rows: &[R],
    ) -> Result<Vec<usize>, GprError> {
        let (_, d) = check_rows(rows, "training inputs")?;
        if names.len() != d {
            return Err(GprError::LengthMismatch {
                what: "feature names for the columns",
                expected: d,
                found: names.len(),
            });
        }
        match self {
            FeatureChoice::All => Ok((0..d).collect()),
            FeatureChoice::Named(wanted) => {
                let mut idx = Vec::with_capacity(wanted.len());
                for w in wanted {
                    let i = names.iter().position(|n| n == w).ok_or_else(|| {
                        GprError::UnknownFeature {
                            name: w.clone(),
                            available: names.to_vec(),
                        }
                    })?;
                    if idx.contains(&i) {
                        return Err(GprError::InvalidOption(format!(
                            "feature {w:?} is listed twice"
                        )));
                    }
                    idx.push(i);
                }
                Ok(idx)
            }
            FeatureChoice::HighestVariance(k) => {
                if *k == 0 || *k > d {
                    return Err(GprError::InvalidOption(format!(
                        "cannot choose {k} of {d} features"
                    )));
                }
                let var = scaled_variances(rows, d);
                let mut order: Vec<usize> = (0..d).collect();
                // Highest variance first; ties to the earlier column.
                order.sort_by(|&a, &b| var[b].total_cmp(&var[a]).then(a.cmp(&b)));
                let mut idx: Vec<usize> = order[..*k].to_vec();
                if let Some(&i) = idx.iter().find(|&&i| var[i] <= 0.0) {
                    return Err(GprError::ConstantFeature {
                        feature: names[i].clone(),
                    });
                }
                idx.sort_unstable();
                Ok(idx)
            }
        }
    }
}

/// Where paper 1's rule cannot tell: a runner-up whose scaled variance is at least this
/// fraction of the last chosen feature's is in a near tie with it, and frame noise
/// decides the ranking from one calibration to the next. Measured: on 41-frame sweeps of
/// platform-a over +-1 um, `normalized_variance` and `spectral` (0.1% apart) swapped
/// places in 5 of 12 sweeps and the cross-validated RMSE went from 0.047 to 0.27 um with
/// them; on platform-b over +-3 um, `brenner`, `gray_variance`, `normalized_variance`,
/// `tenengrad` and `vollath_f4` lie within 1.4% of each other. On platform-a over +-3 um
/// the runner-up is 7% behind, not a tie.
pub const NEAR_TIE_VARIANCE_RATIO: f64 = 0.95;

impl FeatureChoice {
    /// The column sets worth cross-validating against each other: the one [`choose`]
    /// picks first, then, for paper 1's rule only, the same set with its last-ranked
    /// feature swapped for each runner-up in a near tie with it
    /// ([`NEAR_TIE_VARIANCE_RATIO`]), each in column order. A named list and `All` have
    /// one candidate.
    ///
    /// [`choose`]: FeatureChoice::choose
    pub fn candidates<R: AsRef<[f64]>>(
        &self,
        names: &[String],
        rows: &[R],
    ) -> Result<Vec<Vec<usize>>, GprError> {
        let first = self.choose(names, rows)?;
        let FeatureChoice::HighestVariance(k) = self else {
            return Ok(vec![first]);
        };
        let d = names.len();
        let var = scaled_variances(rows, d);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| var[b].total_cmp(&var[a]).then(a.cmp(&b)));
        let last = order[k - 1];
        let mut out = vec![first];
        for &r in &order[*k..] {
            if var[r] > 0.0 && var[r] >= NEAR_TIE_VARIANCE_RATIO * var[last] {
                let mut c: Vec<usize> = order[..k - 1].to_vec();
                c.push(r);
                c.sort_unstable();
                out.push(c);
            }
        }
        Ok(out)
    }
}

/// Population variance of each column after min-max scaling to `[0, 1]`
/// (zero for a constant column).
pub fn scaled_variances<R: AsRef<[f64]>>(rows: &[R], d: usize) -> Vec<f64> {
    let n = rows.len() as f64;
    (0..d)
        .map(|k| {
            let col = rows.iter().map(|r| r.as_ref()[k]);
            let (lo, hi) = col
                .clone()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                    (l.min(v), h.max(v))
                });
            let range = hi - lo;
            if !(range > 0.0 && range.is_finite()) {
                return 0.0;
            }
            let scaled = col.map(|v| (v - lo) / range);
            let mean = scaled.clone().sum::<f64>() / n;
            scaled.map(|s| (s - mean) * (s - mean)).sum::<f64>() / n
        })
        .collect()
}

/// The columns `idx` of every row, in that order.
pub fn select_columns<R: AsRef<[f64]>>(rows: &[R], idx: &[usize]) -> Vec<Vec<f64>> {
    rows.iter()
        .map(|r| {
            let r = r.as_ref();
            idx.iter().filter_map(|&i| r.get(i).copied()).collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn paper_rule_picks_the_two_highest_variance_features() {
        // After scaling to [0, 1]: column 0 is 0, 1/3, 2/3, 1 (variance
        // 5/36), column 1 is 0, 1/2, 1/2, 1 (1/8, despite raw values in the
        // thousands), column 2 is 0, 0, 1, 1 (1/4, the highest), column 3 is
        // constant (0).
        let rows = vec![
            vec![0.0, 1000.0, -5.0, 7.0],
            vec![1.0, 3000.0, -5.0, 7.0],
            vec![2.0, 3000.0, 5.0, 7.0],
            vec![3.0, 5000.0, 5.0, 7.0],
        ];
        let n = names(&["entropy", "laplacian_variance", "tenengrad", "constant"]);
        let var = scaled_variances(&rows, 4);
        let want = [5.0 / 36.0, 0.125, 0.25, 0.0];
        for (v, w) in var.iter().zip(want) {
            assert!((v - w).abs() < 1e-15, "{var:?}");
        }
        let idx = FeatureChoice::HighestVariance(2).choose(&n, &rows).unwrap();
        assert_eq!(idx, vec![0, 2]);
        assert_eq!(
            select_columns(&rows, &idx),
            vec![
                vec![0.0, -5.0],
                vec![1.0, -5.0],
                vec![2.0, 5.0],
                vec![3.0, 5.0]
            ]
        );
        // Asking for all four picks the constant one: an error naming it.
        assert!(matches!(
            FeatureChoice::HighestVariance(4).choose(&n, &rows),
            Err(GprError::ConstantFeature { feature }) if feature == "constant"
        ));
    }

    #[test]
    fn a_near_tie_in_the_ranking_gives_each_tied_set_as_a_candidate() {
        // Scaled variances: column 0 1/4 (first), column 1 5/36 = 0.1389 (second),
        // column 2 0.1376 (1% behind it: a near tie), column 3 1/8 (10% behind: not).
        let rows = vec![
            vec![0.0, 0.0, 0.0, 0.0],
            vec![0.0, 1.0, 1.05, 1.0],
            vec![1.0, 2.0, 2.0, 1.0],
            vec![1.0, 3.0, 3.0, 2.0],
        ];
        let var = scaled_variances(&rows, 4);
        assert!((var[2] / var[1] - 0.990).abs() < 0.001, "{var:?}");
        assert!(var[3] / var[1] < NEAR_TIE_VARIANCE_RATIO, "{var:?}");
        let n = names(&["a", "b", "c", "d"]);
        let rule = FeatureChoice::HighestVariance(2);
        assert_eq!(rule.choose(&n, &rows).unwrap(), vec![0, 1]);
        assert_eq!(
            rule.candidates(&n, &rows).unwrap(),
            vec![vec![0, 1], vec![0, 2]]
        );
        // A named list and All are what they say.
        let named = FeatureChoice::Named(vec!["d".into(), "a".into()]);
        assert_eq!(named.candidates(&n, &rows).unwrap(), vec![vec![3, 0]]);
        assert_eq!(
            FeatureChoice::All.candidates(&n, &rows).unwrap(),
            vec![vec![0, 1, 2, 3]]
        );
    }

    #[test]
    fn named_and_all() {
        let rows = vec![vec![0.0, 1.0, 2.0], vec![1.0, 0.0, 3.0]];
        let n = names(&["a", "b", "c"]);
        assert_eq!(FeatureChoice::All.choose(&n, &rows).unwrap(), vec![0, 1, 2]);
        let c: FeatureChoice = "c, a".parse().unwrap();
        assert_eq!(c.choose(&n, &rows).unwrap(), vec![2, 0]);
        assert!(matches!(
            FeatureChoice::Named(names(&["x"])).choose(&n, &rows),
            Err(GprError::UnknownFeature { .. })
        ));
        assert!(FeatureChoice::Named(names(&["a", "a"]))
            .choose(&n, &rows)
            .is_err());
        assert_eq!(
            "auto".parse::<FeatureChoice>().unwrap(),
            FeatureChoice::default()
        );
        assert_eq!("all".parse::<FeatureChoice>().unwrap(), FeatureChoice::All);
        assert!(",".parse::<FeatureChoice>().is_err());
        assert!(FeatureChoice::All.choose(&names(&["a"]), &rows).is_err());
    }
}
