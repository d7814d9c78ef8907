//! One stage's model: the dimension check of incoming transitions, a fresh model of the
//! configured kind ([`AnyModel`]) and its training step, and the checkpoint file `<run-dir>/models/stage-<n>.model`
//! (written atomically: temporary file, fsync, rename, directory fsync) with the
//! decision whether a checkpoint found at start can be used.

use crate::config::{LearnerConfig, ModelChoice};
use crate::transitions_log::LogRecord;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use tasklevel_models::io::{self as model_io, ModelKind};
use tasklevel_models::{AnyModel, Lwr, ModelError, StochasticNn, TrainReport};
use tasklevel_msgs::{MODEL_KIND_LWR, MODEL_KIND_NN};
use tasklevel_task::{ChainSpec, StageSpec};

/// Why a transition does not fit the configured chain.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DimError {
    /// The stage index is beyond the chain.
    #[error("stage {stage} is not a stage of the chain (it has {stages})")]
    Stage {
        /// The stage index claimed.
        stage: u32,
        /// Number of stages of the chain.
        stages: usize,
    },
    /// A vector has the wrong length.
    #[error("stage {stage}: {field} has dimension {got}, the {set} feature set needs {expected}")]
    Dim {
        /// The stage index.
        stage: u32,
        /// Which vector: `"state"`, `"action"` or `"next_state"`.
        field: &'static str,
        /// Length the chain needs.
        expected: usize,
        /// Length received.
        got: usize,
        /// Name of the configured feature set.
        set: &'static str,
    },
}

/// Checks stage index and vector lengths against the chain of the configured feature
/// set: state = `dims[n]`, action = the stage's action dim, next state = `dims[n+1]`.
pub fn check_dims(
    spec: &ChainSpec,
    stage: u32,
    state: usize,
    action: usize,
    next_state: usize,
) -> Result<(), DimError> {
    let s = spec.stages.get(stage as usize).ok_or(DimError::Stage {
        stage,
        stages: spec.stages.len(),
    })?;
    let set = spec.feature_set.name();
    for (field, expected, got) in [
        ("state", s.input_dim, state),
        ("action", s.action_dim, action),
        ("next_state", s.output_dim, next_state),
    ] {
        if expected != got {
            return Err(DimError::Dim {
                stage,
                field,
                expected,
                got,
                set,
            });
        }
    }
    Ok(())
}

/// Model input and output dimensions of `stage`: ([x_n; a_n], the learned components
/// of x_{n+1}).
pub fn model_dims(spec: &ChainSpec, stage: usize) -> (usize, usize) {
    spec.stages[stage].model_dims()
}

/// A fresh model of `stage` as configured.
pub fn new_model(
    config: &LearnerConfig,
    stage: usize,
    in_dim: usize,
    out_dim: usize,
) -> Result<AnyModel, ModelError> {
    Ok(match config.model {
        ModelChoice::Nn => AnyModel::Nn(Box::new(StochasticNn::new(
            in_dim,
            out_dim,
            config.nn_config(stage),
        )?)),
        ModelChoice::Lwr => AnyModel::Lwr(Lwr::new(in_dim, out_dim, config.lwr_config())?),
    })
}

/// The `MODEL_KIND_*` code of the model-update header for a model of `kind`.
pub fn update_kind_code(kind: ModelKind) -> u32 {
    match kind {
        ModelKind::Nn => MODEL_KIND_NN,
        ModelKind::Lwr => MODEL_KIND_LWR,
    }
}

/// Adds `samples` of the stage `spec` describes to `model` (their learned components as
/// targets) and retrains once.
pub fn learn(
    model: &mut AnyModel,
    spec: &StageSpec,
    samples: &[&LogRecord],
) -> Result<TrainReport, ModelError> {
    let m = model.as_online_mut();
    for r in samples {
        m.add_sample(&r.input(), &r.target(spec))?;
    }
    m.retrain()
}

/// Name of the directory (inside `models/`) of the snapshot after `episodes` episodes.
pub fn snapshot_dir_name(episodes: u64) -> String {
    format!("after-episode-{episodes:04}")
}

/// Path of the checkpoint of `stage`.
pub fn checkpoint_path(models_dir: &Path, stage: usize) -> PathBuf {
    models_dir.join(format!("stage-{stage}.model"))
}

/// Writes `bytes` to `path` atomically and durably.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    if let Some(dir) = path.parent() {
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// What the checkpoint of a stage was good for at start.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CheckpointUse {
    /// No checkpoint file: the model is built from the log.
    Missing,
    /// The checkpoint holds every logged sample of the stage: used as is.
    Current {
        /// Samples in it (all the stage has, prior data included).
        samples: usize,
    },
    /// The checkpoint holds the first `samples` of the `logged` ones: the rest is added.
    Behind {
        /// Samples in it (the first ones of the stage's).
        samples: usize,
        /// Samples the stage has (prior data included).
        logged: usize,
    },
    /// Unusable (damaged, other kind, dims or settings, or other samples): rebuilt from
    /// the log.
    Rejected {
        /// Why it cannot be used.
        why: String,
    },
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Decodes the checkpoint `bytes` of `stage` and decides whether it can stand in for
/// training on (a prefix of) `logged`, the stage's samples in log order. Returns the
/// model when it can.
pub fn judge_checkpoint(
    bytes: &[u8],
    config: &LearnerConfig,
    (stage, spec): (usize, &StageSpec),
    logged: &[&LogRecord],
) -> (Option<AnyModel>, CheckpointUse) {
    let dims = spec.model_dims();
    let reject = |why: String| (None, CheckpointUse::Rejected { why });
    let header = match model_io::read_header(bytes) {
        Ok(h) => h,
        Err(e) => return reject(e.to_string()),
    };
    let want_kind = match config.model {
        ModelChoice::Nn => ModelKind::Nn,
        ModelChoice::Lwr => ModelKind::Lwr,
    };
    if header.kind != want_kind {
        return reject(format!(
            "it holds a {} model, the config asks for {}",
            header.kind,
            config.model.name()
        ));
    }
    if (header.in_dim, header.out_dim) != dims {
        return reject(format!(
            "its dims {} → {} differ from the stage's {} → {}",
            header.in_dim, header.out_dim, dims.0, dims.1
        ));
    }
    let model = match want_kind {
        ModelKind::Nn => match StochasticNn::from_bytes(bytes) {
            Ok(m) => {
                let want = config.nn_config(stage);
                if *m.config() != want {
                    return reject(format!(
                        "its NN settings differ from the config's (checkpoint {:?}, config {:?})",
                        m.config(),
                        want
                    ));
                }
                let (x, y) = m.samples();
                let k = x.ncols().min(logged.len());
                if let Some(i) = (0..k).find(|&i| {
                    !same_bits(x.column(i).as_slice(), &logged[i].input())
                        || !same_bits(y.column(i).as_slice(), &logged[i].target(spec))
                }) {
                    return reject(format!(
                        "its sample {i} differs from the log's sample {i} of this stage"
                    ));
                }
                AnyModel::Nn(Box::new(m))
            }
            Err(e) => return reject(e.to_string()),
        },
        ModelKind::Lwr => match Lwr::from_bytes(bytes) {
            Ok(m) => AnyModel::Lwr(m),
            Err(e) => return reject(e.to_string()),
        },
    };
    let samples = model.num_samples();
    if samples > logged.len() {
        return reject(format!(
            "it holds {samples} samples, the log only {} of this stage",
            logged.len()
        ));
    }
    let decision = if samples == logged.len() {
        CheckpointUse::Current { samples }
    } else {
        CheckpointUse::Behind {
            samples,
            logged: logged.len(),
        }
    };
    (Some(model), decision)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tasklevel_task::{ActionBounds, FeatureSet, chain_spec};

    #[test]
    fn dims_are_checked_against_the_feature_set() {
        let spec = chain_spec(FeatureSet::Compact, &ActionBounds::default());
        assert_eq!(check_dims(&spec, 0, 10, 1, 11), Ok(()));
        assert_eq!(check_dims(&spec, 1, 11, 2, 13), Ok(()));
        assert_eq!(check_dims(&spec, 2, 13, 0, 7), Ok(()));
        assert_eq!(check_dims(&spec, 3, 7, 0, 2), Ok(()));
        assert!(matches!(
            check_dims(&spec, 4, 2, 0, 2),
            Err(DimError::Stage { stage: 4, .. })
        ));
        let e = check_dims(&spec, 1, 11, 1, 13).expect_err("action");
        assert!(matches!(
            e,
            DimError::Dim {
                field: "action",
                expected: 2,
                got: 1,
                ..
            }
        ));
        assert!(e.to_string().contains("compact"), "{e}");
        assert!(check_dims(&spec, 0, 20, 1, 21).is_err());
        assert!(check_dims(&spec, 2, 14, 0, 7).is_err());
        let with_collision = chain_spec(FeatureSet::CompactCollision, &ActionBounds::default());
        assert_eq!(check_dims(&with_collision, 2, 14, 0, 7), Ok(()));
        let red = chain_spec(FeatureSet::Redundant, &ActionBounds::default());
        assert_eq!(check_dims(&red, 0, 20, 1, 21), Ok(()));
        // The models learn what a stage can change: the grasp height of x1, the lip and
        // the displacement of x2 (the context and the grasp height are carried).
        assert_eq!(model_dims(&red, 1), (23, 15));
        assert_eq!(model_dims(&spec, 0), (11, 1));
        assert_eq!(model_dims(&spec, 1), (13, 4));
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporary() {
        let s = crate::transitions_log::tests::Scratch::new("atomic");
        let p = s.0.join("x.model");
        write_atomic(&p, b"one").expect("write");
        write_atomic(&p, b"two").expect("write");
        assert_eq!(std::fs::read(&p).expect("read"), b"two");
        assert_eq!(std::fs::read_dir(&s.0).expect("ls").count(), 1);
    }
}
