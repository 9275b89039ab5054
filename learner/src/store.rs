//! The run directory: everything a learner must not lose.
//!
//! ```text
//! <run-dir>/config.toml            resolved config (also next to every checkpoint)
//! <run-dir>/baseline.json          plain-MBPO mean curve used for the reward
//! <run-dir>/trajectories/*.bin     every counted or incomplete trajectory (SubmitRequest frames)
//! <run-dir>/checkpoints/{current,best,initial}.ot (+ .json, config.toml; initial: train, untrained)
//! <run-dir>/stages.jsonl           one line per finished stage
//! <run-dir>/state.json             where to resume
//! ```
//! Every write goes to a temporary file that is synced and renamed, so a crash
//! leaves either the old or the new file, never half of one.

use std::io::Write;
use std::path::{Path, PathBuf};

use autombpo_proto::{codec, SubmitRequest, Trajectory};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
pub use crate::failure::RunFailure;

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
    let write = || -> std::io::Result<()> {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)?;
        std::fs::File::open(dir)?.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// The plain-MBPO reward baseline of an env.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Baseline {
    pub preset: String,
    pub env: String,
    /// Mean evaluation return per epoch over `runs`.
    pub curve: Vec<f32>,
    pub runs: Vec<Vec<f32>>,
    /// Each run's MBPO seed, in the order of `runs` (absent in files written before it was).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub seeds: Vec<u64>,
}

/// Where a run resumes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RunState {
    /// Run name (key expressions, trajectory ownership) and seed base, kept for resume.
    #[serde(default)]
    pub run: String,
    #[serde(default)]
    pub seed: u64,
    /// The stage being collected (all earlier ones are trained on).
    pub stage: u32,
    pub best_return: Option<f64>,
    pub best_stage: Option<u32>,
    pub policy_version: u64,
    pub finished: bool,
    /// Why the run stopped short: an episode that cannot run (absent while the run is sound).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failed: Option<RunFailure>,
}

/// An attempt handed out, as `assignments.jsonl` keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct Issued {
    pub episode: u64,
    pub attempt: u64,
    /// The worker slot (`<process>/<slot>`) it went to.
    pub slot: Option<String>,
}

/// One line of `stages.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    pub stage: u32,
    pub episodes: Vec<u64>,
    pub epsilon: f32,
    pub mean_return: f64,
    pub best_return: f64,
    pub ppo_loss: f64,
    pub clip_fraction: f64,
    pub policy_version: u64,
    pub time_ms: u64,
}

#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Opens (creating if needed) a run directory.
    pub fn open(root: &Path) -> Result<Self> {
        for dir in [root.to_path_buf(), root.join("trajectories"), root.join("checkpoints")] {
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        Ok(Self { root: root.to_path_buf() })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    pub fn baseline_path(&self) -> PathBuf {
        self.root.join("baseline.json")
    }

    pub fn checkpoint(&self, name: &str) -> PathBuf {
        self.root.join("checkpoints").join(format!("{name}.ot"))
    }

    pub fn write_config(&self, toml_text: &str) -> Result<()> {
        write_atomic(&self.config_path(), toml_text.as_bytes())?;
        write_atomic(&self.root.join("checkpoints").join("config.toml"), toml_text.as_bytes())
    }

    pub fn read_config(&self) -> Result<String> {
        std::fs::read_to_string(self.config_path()).map_err(|e| Error::io(&self.config_path(), e))
    }

    pub fn write_baseline(&self, baseline: &Baseline) -> Result<()> {
        write_baseline(&self.baseline_path(), baseline)
    }

    /// Persists a trajectory before it is acknowledged; `frame` is its
    /// `SubmitRequest` frame exactly as received.
    pub fn write_trajectory(&self, trajectory: &Trajectory, frame: &[u8]) -> Result<PathBuf> {
        let suffix = if trajectory.complete { "" } else { "-incomplete" };
        let path = self
            .root
            .join("trajectories")
            .join(format!("ep{:06}-{:016x}{suffix}.bin", trajectory.episode, trajectory.attempt));
        write_atomic(&path, frame)?;
        Ok(path)
    }

    /// Every complete trajectory on disk.
    pub fn load_trajectories(&self) -> Result<Vec<Trajectory>> {
        let dir = self.root.join("trajectories");
        let mut out = Vec::new();
        let mut entries: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| Error::io(&dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "bin"))
            .collect();
        entries.sort();
        for path in entries {
            let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
            let request: SubmitRequest = codec::decode_with_limit(&bytes, 1 << 30)
                .map_err(|e| Error::Corrupt(format!("{}: {e}", path.display())))?;
            if request.trajectory.complete {
                out.push(request.trajectory);
            }
        }
        Ok(out)
    }

    /// The stage end's second phase: `checkpoints/next` (the parameters after a stage's update)
    /// becomes `current` when the state on disk has committed its version, and is dropped when
    /// it has not (the learner died before the commit: the stage is redone from `current`).
    pub fn settle_next(&self, committed_version: u64) -> Result<()> {
        let (next, current) = (self.checkpoint("next"), self.checkpoint("current"));
        let meta = next.with_extension("json");
        let version = std::fs::read(&meta)
            .ok()
            .and_then(|bytes| serde_json::from_slice::<serde_json::Value>(&bytes).ok())
            .and_then(|v| v["version"].as_u64());
        if version == Some(committed_version) {
            // Parameters first, their version last: a promotion cut short is finished next time.
            if next.exists() {
                std::fs::rename(&next, &current).map_err(|e| Error::io(&next, e))?;
            }
            std::fs::rename(&meta, current.with_extension("json")).map_err(|e| Error::io(&meta, e))?;
            return Ok(());
        }
        for path in [&next, &meta] {
            match std::fs::remove_file(path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(Error::io(path, e)),
                _ => {}
            }
        }
        Ok(())
    }

    pub fn write_state(&self, state: &RunState) -> Result<()> {
        let text = serde_json::to_vec_pretty(state).map_err(|e| Error::Corrupt(e.to_string()))?;
        write_atomic(&self.root.join("state.json"), &text)
    }

    pub fn read_state(&self) -> Result<Option<RunState>> {
        let path = self.root.join("state.json");
        match std::fs::read(&path) {
            Ok(bytes) => {
                serde_json::from_slice(&bytes).map(Some).map_err(|e| Error::Corrupt(format!("{}: {e}", path.display())))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&path, e)),
        }
    }

    /// Appends a stage record (rewriting the log atomically).
    pub fn append_stage(&self, record: &StageRecord) -> Result<()> {
        let path = self.root.join("stages.jsonl");
        let mut text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(Error::io(&path, e)),
        };
        // A resumed stage replaces its earlier line instead of repeating it.
        let stage_key = format!("{{\"stage\":{},", record.stage);
        text = text.lines().filter(|l| !l.starts_with(&stage_key)).map(|l| format!("{l}\n")).collect();
        text.push_str(&serde_json::to_string(record).map_err(|e| Error::Corrupt(e.to_string()))?);
        text.push('\n');
        write_atomic(&path, text.as_bytes())
    }

    /// Records a handed-out attempt, so a resumed learner still accepts its submission.
    pub fn append_assignment(&self, episode: u64, attempt: u64, slot: &str) -> Result<()> {
        let path = self.root.join("assignments.jsonl");
        let line = format!("{}\n", serde_json::json!({"episode": episode, "attempt": attempt, "worker": slot}));
        let mut file =
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(|e| Error::io(&path, e))?;
        file.write_all(line.as_bytes()).and_then(|_| file.sync_data()).map_err(|e| Error::io(&path, e))
    }

    /// Every attempt handed out so far, with its worker slot where the log names one (older
    /// run dirs do not).
    pub fn read_assignments(&self) -> Result<Vec<Issued>> {
        let path = self.root.join("assignments.jsonl");
        let text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(Error::io(&path, e)),
        };
        // A torn last line (crash mid-append) is skipped.
        Ok(text
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter_map(|v| {
                Some(Issued {
                    episode: v["episode"].as_u64()?,
                    attempt: v["attempt"].as_u64()?,
                    slot: v["worker"].as_str().map(str::to_string),
                })
            })
            .collect())
    }

    pub fn read_stages(&self) -> Result<Vec<StageRecord>> {
        let path = self.root.join("stages.jsonl");
        let text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(Error::io(&path, e)),
        };
        text.lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| serde_json::from_str(l).map_err(|e| Error::Corrupt(format!("{}: {e}", path.display()))))
            .collect()
    }
}

pub fn write_baseline(path: &Path, baseline: &Baseline) -> Result<()> {
    let text = serde_json::to_vec_pretty(baseline).map_err(|e| Error::Corrupt(e.to_string()))?;
    write_atomic(path, &text)
}

pub fn read_baseline(path: &Path) -> Result<Option<Baseline>> {
    match std::fs::read(path) {
        Ok(bytes) => {
            serde_json::from_slice(&bytes).map(Some).map_err(|e| Error::Corrupt(format!("{}: {e}", path.display())))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use autombpo_proto::{F32s, RunMode};

    fn trajectory(episode: u64, complete: bool) -> Trajectory {
        Trajectory {
            run: "t".into(),
            episode,
            attempt: 9,
            worker: "w".into(),
            mode: RunMode::Train,
            env: "Hopper".into(),
            seed: 1,
            complete,
            steps: vec![],
            epoch_returns: F32s(vec![1.0]),
            env_failovers: 0,
            model_errors: F32s::default(),
        }
    }

    /// Each cut of a stage end: before the commit `next` goes and `current` stays; after it (or
    /// a promotion cut between its two renames) `next` becomes `current`.
    #[test]
    fn next_becomes_current_only_once_the_state_commits_it() {
        let root = std::env::temp_dir().join(format!("autombpo-settle-{}", std::process::id()));
        let dir = RunDir::open(&root).unwrap();
        std::fs::create_dir_all(root.join("checkpoints")).unwrap();
        let write = |name: &str, params: &str, version: u64| {
            std::fs::write(dir.checkpoint(name), params).unwrap();
            std::fs::write(dir.checkpoint(name).with_extension("json"), format!("{{\"version\": {version}}}")).unwrap();
        };
        let read = |name: &str| {
            let params = std::fs::read_to_string(dir.checkpoint(name)).ok();
            let meta = std::fs::read_to_string(dir.checkpoint(name).with_extension("json")).ok();
            (params, meta)
        };
        let current =
            |params: &str, version: u64| (Some(params.to_string()), Some(format!("{{\"version\": {version}}}")));

        write("current", "p1", 1);
        write("next", "p2", 2);
        dir.settle_next(1).unwrap();
        assert_eq!(read("current"), current("p1", 1), "not committed: current stays");
        assert_eq!(read("next"), (None, None), "and next goes");

        write("next", "p2", 2);
        dir.settle_next(2).unwrap();
        assert_eq!(read("current"), current("p2", 2), "committed: next becomes current");
        assert_eq!(read("next"), (None, None));

        // Cut between the promotion's two renames: the parameters moved, their version did not.
        write("next", "p3", 3);
        std::fs::rename(dir.checkpoint("next"), dir.checkpoint("current")).unwrap();
        dir.settle_next(3).unwrap();
        assert_eq!(read("current"), current("p3", 3), "the promotion is finished");

        // Cut before next's version was written: an uncommitted save.
        std::fs::write(dir.checkpoint("next"), "p4").unwrap();
        dir.settle_next(3).unwrap();
        assert_eq!((read("current"), read("next")), (current("p3", 3), (None, None)));
        dir.settle_next(3).unwrap();
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn trajectories_and_stage_log_survive_reopening() {
        let root = std::env::temp_dir().join(format!("autombpo-store-{}", std::process::id()));
        let dir = RunDir::open(&root).unwrap();
        for t in [trajectory(1, true), trajectory(2, false)] {
            dir.write_trajectory(&t, &codec::encode(&SubmitRequest { trajectory: t.clone() })).unwrap();
        }
        let record = StageRecord {
            stage: 0,
            episodes: vec![1],
            epsilon: 1.0,
            mean_return: 1.0,
            best_return: 1.0,
            ppo_loss: 0.0,
            clip_fraction: 0.0,
            policy_version: 1,
            time_ms: 0,
        };
        dir.append_stage(&record).unwrap();
        dir.append_stage(&record).unwrap();
        let reopened = RunDir::open(&root).unwrap();
        let loaded = reopened.load_trajectories().unwrap();
        assert_eq!(loaded.len(), 1, "incomplete trajectories are kept on disk but not loaded");
        assert_eq!(loaded[0].episode, 1);
        assert_eq!(reopened.read_stages().unwrap().len(), 1, "a repeated stage replaces its line");
        std::fs::remove_dir_all(root).unwrap();
    }
}
