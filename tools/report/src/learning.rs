//! `autombpo-report learning`: plain MBPO on this system against the published learning
//! curves (`reference/mbpo_curves.csv`), a plot per env and a table of the per-epoch gap.

use std::path::{Path, PathBuf};

use autombpo_proto::RunMode;
use plotters::prelude::*;

use super::curves::Curves;
use super::plot::{both, draw_curves, plot_err, register_font};
use crate::error::{Error, Result};
use autombpo_learner::store::{read_baseline, RunDir};

/// The published per-epoch returns of plain MBPO (`reference/mbpo_curves.csv`: `env,epoch,return`,
/// `#` comments) for `env`.
pub fn reference_curve(csv: &Path, env: &str) -> Result<Vec<f32>> {
    let text = std::fs::read_to_string(csv).map_err(|e| Error::io(csv, e))?;
    let mut points = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with("env,") {
            continue;
        }
        let bad = || Error::Corrupt(format!("{}:{}: `{line}` is not env,epoch,return", csv.display(), n + 1));
        let mut cols = line.split(',');
        let (Some(name), Some(epoch), Some(ret)) = (cols.next(), cols.next(), cols.next()) else { return Err(bad()) };
        if name == env {
            let epoch: usize = epoch.trim().parse().map_err(|_| bad())?;
            let ret: f32 = ret.trim().parse().map_err(|_| bad())?;
            points.push((epoch, ret));
        }
    }
    points.sort_by_key(|p| p.0);
    if points.is_empty() {
        return Err(Error::Usage(format!("{} has no curve for {env}", csv.display())));
    }
    if points.iter().enumerate().any(|(i, p)| p.0 != i) {
        return Err(Error::Corrupt(format!("{}: the epochs of {env} are not 0, 1, 2, ...", csv.display())));
    }
    Ok(points.into_iter().map(|p| p.1).collect())
}

/// The per-run curves of a finished baseline, from the `baseline.json` that `autombpo-learner
/// baseline` writes beside its run dir `dir`. It is JSON, so it still reads when the run's
/// trajectory files are frames of another wire-format version.
fn finished_baseline(dir: &Path) -> Result<Option<Vec<Vec<f32>>>> {
    let Some(parent) = dir.parent() else { return Ok(None) };
    Ok(read_baseline(&parent.join("baseline.json"))?.map(|b| b.runs).filter(|runs| !runs.is_empty()))
}

/// The learning curves of the plain-MBPO runs in `dir` (a baseline run dir), one per seed: the
/// finished run, else the longest part handed in by a stopped one; and how many are unfinished.
fn fixed_runs(dir: &Path) -> Result<(Vec<Vec<f32>>, usize)> {
    if !dir.join("trajectories").is_dir() {
        return Err(Error::Usage(format!("{} is not a run dir (no trajectories/)", dir.display())));
    }
    let run = RunDir::open(dir)?;
    let mut runs: Vec<(u64, bool, Vec<f32>)> = run
        .load_trajectories()?
        .into_iter()
        .filter(|t| t.mode == RunMode::Fixed && !t.epoch_returns.is_empty())
        .map(|t| (t.seed, t.complete, t.epoch_returns.0))
        .collect();
    // Per seed: complete first, then the longest.
    runs.sort_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)).then(b.2.len().cmp(&a.2.len())));
    runs.dedup_by_key(|r| r.0);
    let unfinished = runs.iter().filter(|r| !r.1).count();
    Ok((runs.into_iter().map(|r| r.2).collect(), unfinished))
}

/// Plain MBPO on this system against the published curve: a plot per env and a markdown table of
/// the per-epoch gap. `runs` are (env, baseline run dir) pairs.
pub fn learning_report(runs: &[(String, PathBuf)], reference: &Path, out: &Path) -> Result<(String, Vec<PathBuf>)> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    register_font()?;
    let mut md = String::new();
    let mut plots = Vec::new();
    for (env, dir) in runs {
        let reference_curve = reference_curve(reference, env)?;
        let (runs, unfinished) = match finished_baseline(dir)? {
            Some(runs) => (runs, 0),
            None => fixed_runs(dir)?,
        };
        let ours = Curves { label: "this MBPO".into(), runs };
        let published = Curves { label: "published MBPO".into(), runs: vec![reference_curve.clone()] };
        let stats = ours.mean_std();
        let name = format!("learning_{}", env.to_lowercase());
        let title = format!("{env}: plain MBPO against the published curve");
        let sets = [ours.clone(), published];
        plots.extend(both!(out, name, (900, 540), |root| draw_curves(&root, &title, &sets)));
        md.push_str(&format!(
            "### {env}\n\n{} run(s) in `{}`, {unfinished} of them unfinished (the epochs handed in so far; \
             the same command continues them); plot `{name}.png`.\n\n",
            ours.runs.len(),
            dir.display()
        ));
        md.push_str("| epoch | this MBPO (mean ± std) | published | gap | ratio |\n|---|---|---|---|---|\n");
        for (epoch, (mean, std)) in stats.iter().enumerate() {
            let Some(reference) = reference_curve.get(epoch).map(|r| *r as f64) else { break };
            md.push_str(&format!(
                "| {epoch} | {mean:.1} ± {std:.1} | {reference:.1} | {:+.1} | {:.2} |\n",
                mean - reference,
                mean / reference
            ));
        }
        md.push('\n');
    }
    Ok((md, plots))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_csv_reads_per_env_and_refuses_gaps() {
        let dir = std::env::temp_dir().join(format!("autombpo-ref-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let csv = dir.join("ref.csv");
        std::fs::write(&csv, "# note\nenv,epoch,return\nHopper,1,20\nHopper,0,10.5\nAnt,0,3\n").unwrap();
        assert_eq!(reference_curve(&csv, "Hopper").unwrap(), vec![10.5, 20.0]);
        assert_eq!(reference_curve(&csv, "Ant").unwrap(), vec![3.0]);
        std::fs::write(&csv, "Hopper,0,1\nHopper,2,3\n").unwrap();
        assert!(reference_curve(&csv, "Hopper").is_err());
        std::fs::write(&csv, "Hopper,zero,1\n").unwrap();
        assert!(reference_curve(&csv, "Hopper").is_err());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_finished_baseline_reports_from_its_json_whatever_its_trajectories_hold() {
        let root = std::env::temp_dir().join(format!("autombpo-learning-{}", std::process::id()));
        let run_dir = root.join("baseline");
        std::fs::create_dir_all(run_dir.join("trajectories")).unwrap();
        // A trajectory frame of a wire-format version this build does not read.
        std::fs::write(run_dir.join("trajectories").join("ep000000-0.bin"), [0xff; 16]).unwrap();
        let csv = root.join("ref.csv");
        std::fs::write(&csv, "env,epoch,return\nHopper,0,100\nHopper,1,200\n").unwrap();
        let reported = || learning_report(&[("Hopper".into(), run_dir.clone())], &csv, &root.join("out"));
        assert!(reported().is_err(), "an unfinished run is read from its trajectories");
        let baseline = autombpo_learner::store::Baseline {
            preset: "paper-hopper".into(),
            env: "Hopper".into(),
            curve: vec![150.0, 300.0],
            runs: vec![vec![100.0, 200.0], vec![200.0, 400.0]],
            seeds: vec![0, 1],
        };
        autombpo_learner::store::write_baseline(&root.join("baseline.json"), &baseline).unwrap();
        let (markdown, plots) = reported().unwrap();
        assert!(markdown.contains("2 run(s)"), "{markdown}");
        assert!(markdown.contains("| 1 | 300.0 ± 141.4 | 200.0 | +100.0 | 1.50 |"), "{markdown}");
        assert!(plots.iter().all(|p| p.exists()));
        std::fs::remove_dir_all(root).unwrap();
    }
}
