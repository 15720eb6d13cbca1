//! Reference check against scikit-learn's `GaussianProcessRegressor` (issue 4:
//! "the fit must be as good as an independent reference implementation of
//! the same model").
//!
//! Data: `host/tests/data/gpr_reference.csv`, a synthetic focus sweep (200
//! training and 100 test rows, four features) described in
//! `host/tests/data/gpr_reference.py`. That script fits scikit-learn's
//! `ConstantKernel * RBF(ARD) + WhiteKernel` with `n_restarts_optimizer=5` on
//! the same scaled data and printed the constants below; re-run it as its
//! header says and paste its output here when the data set changes.

use super::gp::{FitOptions, GpModel};
use super::kernel::Hyperparameters;

// scikit-learn 1.9.1, numpy 2.4.6:
// 1.48**2 * RBF(length_scale=[2.01, 0.537, 0.529, 2.34]) + WhiteKernel(noise_level=0.000345)
const SKLEARN_LML: f64 = 442.45893469496457;
const SKLEARN_CONSTANT: f64 = 2.204371444299325;
const SKLEARN_LENGTH_SCALES: [f64; 4] = [
    2.0074974000737726,
    0.5369660701042124,
    0.5287590089812939,
    2.339524743815683,
];
const SKLEARN_NOISE_LEVEL: f64 = 0.0003452298313523417;
const SKLEARN_TEST_RMSE_UM: f64 = 0.04208854867752309;

type Split = (Vec<Vec<f64>>, Vec<f64>);

/// The training and test rows of the reference CSV.
fn reference_data() -> (Split, Split) {
    let text = include_str!("../../tests/data/gpr_reference.csv");
    let mut train = (Vec::new(), Vec::new());
    let mut test = (Vec::new(), Vec::new());
    for line in text.lines().skip(1) {
        let mut cols = line.split(',');
        let set = cols.next().unwrap();
        let v: Vec<f64> = cols.map(|c| c.parse().unwrap()).collect();
        let part = if set == "train" {
            &mut train
        } else {
            &mut test
        };
        part.0.push(v[1..].to_vec());
        part.1.push(v[0]);
    }
    (train, test)
}

fn test_rmse(model: &GpModel, test: &Split) -> f64 {
    let sq: f64 = test
        .0
        .iter()
        .zip(&test.1)
        .map(|(x, z)| (model.predict_mean(x).unwrap() - z).powi(2))
        .sum();
    (sq / test.1.len() as f64).sqrt()
}

#[test]
fn same_likelihood_as_scikit_learn_at_its_hyperparameters() {
    // The same model on both sides: our log marginal likelihood at
    // scikit-learn's optimum is scikit-learn's value.
    let (train, _) = reference_data();
    assert_eq!(train.1.len(), 200);
    let opts = FitOptions {
        threads: Some(1),
        ..FitOptions::default()
    };
    let model = GpModel::fit(&train.0, &train.1, &opts).unwrap();
    let h = Hyperparameters {
        constant: SKLEARN_CONSTANT,
        length_scales: SKLEARN_LENGTH_SCALES.to_vec(),
        noise_level: SKLEARN_NOISE_LEVEL,
    };
    let at_sklearn = model.log_marginal_likelihood_at(&h).unwrap().unwrap();
    assert!(
        (at_sklearn - SKLEARN_LML).abs() < 1e-8 * SKLEARN_LML.abs(),
        "ours at scikit-learn's hyperparameters {at_sklearn}, scikit-learn {SKLEARN_LML}"
    );
}

#[test]
fn fit_is_no_worse_than_scikit_learn() {
    let (train, test) = reference_data();
    let opts = FitOptions {
        threads: Some(1),
        ..FitOptions::default()
    };
    let model = GpModel::fit(&train.0, &train.1, &opts).unwrap();
    let lml = model.log_marginal_likelihood();
    assert!(
        lml >= SKLEARN_LML - 1e-6 * SKLEARN_LML.abs(),
        "log marginal likelihood {lml} < scikit-learn's {SKLEARN_LML}"
    );
    let rmse = test_rmse(&model, &test);
    eprintln!(
        "zfocus: log marginal likelihood {lml}, test RMSE {rmse} um, {:?}; scikit-learn: {SKLEARN_LML}, {SKLEARN_TEST_RMSE_UM} um",
        model.hyperparameters()
    );
    assert!(
        rmse <= SKLEARN_TEST_RMSE_UM * 1.01,
        "test RMSE {rmse} um > scikit-learn's {SKLEARN_TEST_RMSE_UM} um"
    );
}
