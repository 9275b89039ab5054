//! Reading run dirs for the report: JSON files, their curves, comparison runs and the training
//! run behind an evaluation.

use std::path::{Path, PathBuf};

use autombpo_proto::RunMode;

use super::curves::Curves;
use crate::error::{Error, Result};
use autombpo_learner::store::RunDir;

pub(super) fn curves_of(value: &serde_json::Value) -> Vec<Vec<f32>> {
    value
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|r| r.get("returns").unwrap_or(r).as_array())
                .map(|r| r.iter().filter_map(|x| x.as_f64()).map(|x| x as f32).collect())
                .collect()
        })
        .unwrap_or_default()
}

pub(super) fn read_json(path: &Path) -> Result<Option<serde_json::Value>> {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            serde_json::from_str(&text).map(Some).map_err(|e| Error::Corrupt(format!("{}: {e}", path.display())))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

/// A PBT run's curves: the population's best member at each epoch, and every member.
pub(super) fn pbt_curves(label: &str, pbt: &serde_json::Value) -> Vec<Curves> {
    let best: Vec<f32> = pbt["best_curve"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).map(|x| x as f32).collect())
        .unwrap_or_default();
    vec![
        Curves { label: format!("{label} (best member)"), runs: vec![best] },
        Curves { label: format!("{label} (members)"), runs: curves_of(&pbt["members"]) },
    ]
}

/// The curves another run dir contributes to the comparison, labelled `label`.
pub fn comparison_curves(label: &str, dir: &Path) -> Result<Vec<Curves>> {
    let sets = if let Some(pbt) = read_json(&dir.join("pbt.json"))? {
        pbt_curves(label, &pbt)
    } else if let Some(eval) = read_json(&dir.join("eval.json"))? {
        vec![Curves { label: format!("{label} (eval)"), runs: curves_of(&eval["controller_runs"]) }]
    } else if dir.join("stages.jsonl").is_file() {
        let run = RunDir::open(dir)?;
        let last: Vec<u64> = run.read_stages()?.last().map(|s| s.episodes.clone()).unwrap_or_default();
        let runs = run
            .load_trajectories()?
            .into_iter()
            .filter(|t| t.complete && t.mode == RunMode::Train && last.contains(&t.episode))
            .map(|t| t.epoch_returns.0)
            .collect();
        vec![Curves { label: format!("{label} (last stage)"), runs }]
    } else {
        Vec::new()
    };
    let sets: Vec<Curves> = sets.into_iter().filter(|c| !c.runs.is_empty()).collect();
    if sets.is_empty() {
        return Err(Error::Usage(format!(
            "{} has no learning curves (no pbt.json, eval.json or finished stage)",
            dir.display()
        )));
    }
    Ok(sets)
}

/// The run that trained the controller an evaluation used: the nearest directory above its
/// `controller` path (`D/best`, `D/current`, a checkpoint file) that holds stages.
pub(super) fn training_dir(run_dir: &Path, eval: Option<&serde_json::Value>) -> Option<PathBuf> {
    let controller = eval.and_then(|e| e["controller"].as_str()).map(PathBuf::from);
    let Some(controller) = controller else {
        return run_dir.join("stages.jsonl").is_file().then(|| run_dir.to_path_buf());
    };
    controller
        .ancestors()
        .find(|d| d.join("stages.jsonl").is_file() && d.join("trajectories").is_dir())
        .map(Path::to_path_buf)
}
