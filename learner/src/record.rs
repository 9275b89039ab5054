//! Run records on disk, as RL users read them: a Zenoh subscriber to a run's metrics
//! (docs/METRICS.md, "Records on disk") that writes TensorBoard event files and one CSV per
//! hyper-episode.
//!
//! TensorBoard's format is TFRecord framing around `Event` protobufs. The Rust crates that
//! write it are unmaintained (`tensorboard-rs`: archived upstream, protobuf 2, image 0.23), so
//! the two messages a scalar needs are declared here with `prost` (the maintained protobuf
//! crate) and framed with `crc32c`; the test reads the files back with TensorBoard's own reader.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use autombpo_proto::keys::{Role, RunKeys};
use autombpo_proto::MetricsRecord;
use prost::Message;
use tokio_util::sync::CancellationToken;
use tracing::warn;

use crate::error::{Error, Result};
use crate::store::write_atomic;

/// Event files and tables kept open at once; the least recently used is closed beyond it (a
/// closed one is reopened, as a new event file, if its run goes on).
const MAX_OPEN: usize = 64;
/// Rows a table keeps (an MBPO run has hundreds of epochs at most): a record past it is refused,
/// so a flood of made-up epoch numbers cannot grow a table without bound.
const MAX_ROWS: usize = 10_000;

/// `tensorflow/core/util/event.proto`'s `Event`, the fields a scalar summary needs. `what` is a
/// oneof there; optional fields with the same numbers encode the same bytes.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
}

/// `tensorflow/core/framework/summary.proto`'s `Summary`.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `Summary.Value` with the `simple_value` arm of its oneof (optional, so that 0 is written).
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

/// TFRecord's masked CRC-32C.
fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TensorBoard event file: `events.out.tfevents.<secs>.<host>.<pid>.<n>`.
pub struct EventFile {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventFile {
    /// A new event file in `dir` (made if missing), headed by the file-version event.
    pub fn create(dir: &Path, wall_time: f64) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let host = hostname();
        let pid = std::process::id();
        let path = (0..)
            .map(|n| dir.join(format!("events.out.tfevents.{}.{host}.{pid}.{n}", wall_time as u64)))
            .find(|p| !p.exists())
            .unwrap_or_else(|| dir.join("events.out.tfevents"));
        let file = File::create(&path).map_err(|e| Error::io(&path, e))?;
        let mut events = Self { path, out: BufWriter::new(file) };
        events.write(&Event { wall_time, step: 0, file_version: Some("brain.Event:2".into()), summary: None })?;
        Ok(events)
    }

    /// Appends one event with a scalar per `(tag, value)`.
    pub fn scalars(&mut self, wall_time: f64, step: i64, values: &[(String, f32)]) -> Result<()> {
        let value = values.iter().map(|(tag, v)| SummaryValue { tag: tag.clone(), simple_value: Some(*v) }).collect();
        self.write(&Event { wall_time, step, file_version: None, summary: Some(Summary { value }) })
    }

    fn write(&mut self, event: &Event) -> Result<()> {
        let data = event.encode_to_vec();
        let len = (data.len() as u64).to_le_bytes();
        let mut frame = Vec::with_capacity(data.len() + 16);
        frame.extend_from_slice(&len);
        frame.extend_from_slice(&masked_crc(&len).to_le_bytes());
        frame.extend_from_slice(&data);
        frame.extend_from_slice(&masked_crc(&data).to_le_bytes());
        self.out.write_all(&frame).map_err(|e| Error::io(&self.path, e))
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out.flush().map_err(|e| Error::io(&self.path, e))
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| safe_name(h.trim()))
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into())
}

/// A name from the network made safe as one path component: `[A-Za-z0-9_.-]`, never starting
/// with a dot (no `..`, no hidden files), at most 64 characters.
fn safe_name(raw: &str) -> String {
    let name: String = raw
        .chars()
        .take(64)
        .map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.' { c } else { '_' })
        .collect();
    match name.strip_prefix('.') {
        Some(rest) => format!("_{rest}"),
        None if name.is_empty() => "_".into(),
        None => name,
    }
}

/// Rows keyed by an index (a worker's epoch, the learner's stage), written whole as CSV after
/// each change, with a header of every column seen so far.
struct Table {
    path: PathBuf,
    leading: &'static [&'static str],
    rows: BTreeMap<u64, BTreeMap<String, String>>,
}

impl Table {
    /// The table at `path`, with the rows an earlier recorder wrote there (a restarted learner
    /// or monitor goes on with the same file).
    fn open(path: PathBuf, leading: &'static [&'static str]) -> Result<Self> {
        let mut rows = BTreeMap::new();
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        if path.exists() {
            let mut reader = csv::Reader::from_path(&path).map_err(|e| csv_err(&path, e))?;
            let header = reader.headers().map_err(|e| csv_err(&path, e))?.clone();
            for row in reader.records() {
                let row = row.map_err(|e| csv_err(&path, e))?;
                let cells: BTreeMap<String, String> = header
                    .iter()
                    .zip(row.iter())
                    .filter(|(_, v)| !v.is_empty())
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect();
                if let Some(index) = cells.get(leading[0]).and_then(|i| i.parse::<u64>().ok()) {
                    rows.insert(index, cells);
                }
            }
        }
        Ok(Self { path, leading, rows })
    }

    /// Sets row `index`. A row from another attempt of the same run (an episode run again
    /// after its worker was lost) ends the earlier attempt's rows from that index on, so the
    /// table always holds one consistent run.
    fn set(&mut self, index: u64, cells: BTreeMap<String, String>) -> Result<()> {
        if !self.rows.contains_key(&index) && self.rows.len() >= MAX_ROWS {
            return Err(Error::Usage(format!("{}: already {MAX_ROWS} rows, row {index} refused", self.path.display())));
        }
        let attempt = cells.get("attempt").cloned();
        self.rows.retain(|&i, row| i < index || row.get("attempt") == attempt.as_ref());
        self.rows.insert(index, cells);
        let metric_columns: BTreeSet<&String> =
            self.rows.values().flat_map(|r| r.keys()).filter(|k| !self.leading.contains(&k.as_str())).collect();
        let columns: Vec<&str> =
            self.leading.iter().copied().chain(metric_columns.iter().map(|c| c.as_str())).collect();
        let mut writer = csv::Writer::from_writer(Vec::new());
        writer.write_record(&columns).map_err(|e| csv_err(&self.path, e))?;
        for row in self.rows.values() {
            let cells = columns.iter().map(|c| row.get(*c).map(String::as_str).unwrap_or(""));
            writer.write_record(cells).map_err(|e| csv_err(&self.path, e))?;
        }
        let bytes = writer.into_inner().map_err(|e| Error::Usage(format!("{}: {e}", self.path.display())))?;
        write_atomic(&self.path, &bytes)
    }
}

fn csv_err(path: &Path, e: csv::Error) -> Error {
    Error::Corrupt(format!("{}: {e}", path.display()))
}

/// Leading columns of a worker's per-epoch table; the metric names follow, sorted.
const EPOCH_COLUMNS: &[&str] = &["epoch", "env_steps", "time_ms", "source", "attempt"];
/// Leading columns of the learner's per-stage table.
const STAGE_COLUMNS: &[&str] = &["stage", "hyper_episodes", "time_ms", "source"];

/// Metrics that are a table's leading columns already (its index and step).
const INDEX_METRICS: &[&str] = &["charts/epoch", "charts/env_steps", "charts/stage", "charts/hyper_episodes"];

struct Open {
    events: EventFile,
    table: Option<Table>,
    last_used: u64,
}

/// Writes a run's metric records under `dir`: `tensorboard/<name>/events.out.tfevents.*` and
/// `csv/<name>.csv`, where `<name>` is `learner`, or `<mode>/episode-<N>` for a worker's
/// hyper-episode (every attempt of it: a re-run's events follow the earlier ones from its first
/// step again; its rows replace theirs).
pub struct Recorder {
    dir: PathBuf,
    open: HashMap<String, Open>,
    clock: u64,
}

impl Recorder {
    pub fn new(dir: &Path) -> Self {
        Self { dir: dir.to_path_buf(), open: HashMap::new(), clock: 0 }
    }

    /// Records one metric record; kinds that are no time series (the learner's 2 s `status`
    /// heartbeat) are left out.
    pub fn record(&mut self, record: &MetricsRecord) -> Result<()> {
        let Some(entry) = Entry::of(record) else { return Ok(()) };
        let wall_time = record.time_ms as f64 / 1000.0;
        let csv_path = self.dir.join("csv").join(format!("{}.csv", entry.name.replace('/', "-")));
        let open = self.open_for(&entry.name, wall_time)?;
        let scalars: Vec<(String, f32)> =
            record.values.iter().map(|(k, v)| (format!("{}{k}", entry.prefix), *v as f32)).collect();
        open.events.scalars(wall_time, entry.step, &scalars)?;
        open.events.flush()?;
        if let Some((index, leading)) = entry.row {
            let table = match &mut open.table {
                Some(table) => table,
                None => open.table.insert(Table::open(csv_path, leading)?),
            };
            let mut cells: BTreeMap<String, String> = record
                .values
                .iter()
                .filter(|(k, _)| !INDEX_METRICS.contains(&k.as_str()))
                .map(|(k, v)| (k.clone(), v.to_string()))
                .collect();
            cells.insert(leading[0].into(), index.to_string());
            cells.insert(leading[1].into(), entry.step.to_string());
            cells.insert("time_ms".into(), record.time_ms.to_string());
            cells.insert("source".into(), record.source.clone());
            if let Some(attempt) = record.tags.get("attempt") {
                cells.insert("attempt".into(), attempt.clone());
            }
            table.set(index, cells)?;
        }
        if entry.last {
            self.open.remove(&entry.name);
        }
        Ok(())
    }

    fn open_for(&mut self, name: &str, wall_time: f64) -> Result<&mut Open> {
        self.clock += 1;
        if !self.open.contains_key(name) {
            if self.open.len() >= MAX_OPEN {
                if let Some(oldest) = self.open.iter().min_by_key(|(_, o)| o.last_used).map(|(n, _)| n.clone()) {
                    self.open.remove(&oldest);
                }
            }
            let events = EventFile::create(&self.dir.join("tensorboard").join(name), wall_time)?;
            self.open.insert(name.to_string(), Open { events, table: None, last_used: 0 });
        }
        let open = self.open.get_mut(name).ok_or_else(|| Error::Usage("recorder: lost an open file".into()))?;
        open.last_used = self.clock;
        Ok(open)
    }
}

/// Where one record goes: the TensorBoard run, its step, the tag prefix and the CSV row.
struct Entry {
    name: String,
    step: i64,
    prefix: &'static str,
    row: Option<(u64, &'static [&'static str])>,
    /// The last epoch of its hyper-episode: the files are closed after it.
    last: bool,
}

impl Entry {
    fn of(record: &MetricsRecord) -> Option<Self> {
        let value = |name: &str| record.values.get(name).copied();
        if record.role == Role::Learner.as_str() {
            if record.event != "stage" {
                return None;
            }
            let stage = value("charts/stage")?.max(0.0) as u64;
            let step = value("charts/hyper_episodes").unwrap_or(stage as f64 + 1.0) as i64;
            let name = match record.source.as_str() {
                "learner" => "learner".to_string(),
                id => format!("learner-{}", safe_name(id)),
            };
            return Some(Self { name, step, prefix: "", row: Some((stage, STAGE_COLUMNS)), last: false });
        }
        if record.role != Role::Worker.as_str() {
            return None;
        }
        let mode = safe_name(record.tags.get("mode").map(String::as_str).unwrap_or("worker"));
        let run = match record.tags.get("episode").and_then(|e| e.parse::<u64>().ok()) {
            Some(episode) => format!("episode-{episode:04}"),
            None => format!("{}-slot-{}", safe_name(&record.source), safe_name(record.tags.get("slot")?)),
        };
        let name = format!("{mode}/{run}");
        let step = value("charts/env_steps").unwrap_or(0.0) as i64;
        match record.event.as_str() {
            "epoch" => {
                let epoch = value("charts/epoch")?.max(0.0) as u64;
                let n_epochs = record.tags.get("n_epochs").and_then(|n| n.parse::<u64>().ok());
                let last = n_epochs.is_some_and(|n| epoch + 1 >= n);
                Some(Self { name, step, prefix: "", row: Some((epoch, EPOCH_COLUMNS)), last })
            }
            "hyper_step" => Some(Self { name, step, prefix: "hyper_step/", row: None, last: false }),
            _ => None,
        }
    }
}

/// Subscribes to `run`'s metrics on `session` and records them under `dir` until `shutdown`.
/// A record that cannot be written is logged and skipped: recording never stops the caller.
pub async fn record_run(
    session: zenoh::Session,
    keys: RunKeys,
    dir: PathBuf,
    shutdown: CancellationToken,
) -> Result<()> {
    let metrics = session.declare_subscriber(keys.metrics_all()).await.map_err(Error::zenoh)?;
    let mut recorder = Recorder::new(&dir);
    let mut failing = false;
    // One warning per run of failures, not one per record.
    let mut write = |payload: &[u8]| {
        let Ok(record) = MetricsRecord::from_json(payload) else { return };
        match recorder.record(&record) {
            Ok(()) => failing = false,
            Err(e) if !failing => {
                warn!(error = %e, dir = %dir.display(), "recording metrics failed");
                failing = true;
            }
            Err(_) => {}
        }
    };
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            sample = metrics.recv_async() => {
                let Ok(sample) = sample else { break };
                write(&sample.payload().to_bytes());
            }
        }
    }
    // Records already delivered are written before returning.
    while let Ok(Some(sample)) = metrics.try_recv() {
        write(&sample.payload().to_bytes());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn worker_epoch(episode: &str, epoch: u64, n_epochs: u64, extra: Option<(&str, f64)>) -> MetricsRecord {
        let mut r = MetricsRecord::new("r", "worker", "w1", "epoch")
            .tag("mode", "train")
            .tag("episode", episode)
            .tag("n_epochs", n_epochs.to_string())
            .value("charts/epoch", epoch as f64)
            .value("charts/env_steps", 1000.0 + 200.0 * (epoch + 1) as f64)
            .value("charts/eval_return", -1000.0 + epoch as f64);
        if let Some((k, v)) = extra {
            r = r.value(k, v);
        }
        r
    }

    struct Dir(PathBuf);
    impl Dir {
        fn new(tag: &str) -> Self {
            let p = std::env::temp_dir().join(format!("autombpo-record-{tag}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&p);
            Self(p)
        }
    }
    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn frames(path: &Path) -> Vec<Event> {
        let bytes = std::fs::read(path).unwrap();
        let mut at = 0;
        let mut events = Vec::new();
        while at < bytes.len() {
            let len_bytes = &bytes[at..at + 8];
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
            assert_eq!(u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()), masked_crc(len_bytes));
            let data = &bytes[at + 12..at + 12 + len];
            assert_eq!(u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap()), masked_crc(data));
            events.push(Event::decode(data).unwrap());
            at += 16 + len;
        }
        events
    }

    fn event_files(dir: &Path) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        files
    }

    #[test]
    fn masked_crc_matches_tfrecord() {
        // TFRecord's masking of CRC-32C("123456789") = 0xe3069283, as TensorFlow computes it.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8));
    }

    #[test]
    fn a_hyper_episode_becomes_an_event_file_and_a_csv_with_every_column() {
        let dir = Dir::new("episode");
        let mut recorder = Recorder::new(&dir.0);
        let hyper = MetricsRecord::new("r", "worker", "w1", "hyper_step")
            .tag("mode", "train")
            .tag("episode", "7")
            .value("charts/env_steps", 1025.0)
            .value("charts/real_ratio", 0.0);
        recorder.record(&hyper).unwrap();
        recorder.record(&worker_epoch("7", 0, 2, None)).unwrap();
        recorder.record(&worker_epoch("7", 1, 2, Some(("losses/model", 0.5)))).unwrap();
        assert!(recorder.open.is_empty(), "the last epoch closes the episode's files");

        let files = event_files(&dir.0.join("tensorboard/train/episode-0007"));
        assert_eq!(files.len(), 1);
        let events = frames(&files[0]);
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        let hyper_event = events[1].summary.as_ref().unwrap();
        assert_eq!(events[1].step, 1025);
        let zero = hyper_event.value.iter().find(|v| v.tag == "hyper_step/charts/real_ratio").unwrap();
        assert_eq!(zero.simple_value, Some(0.0), "a zero is written, not dropped");
        assert_eq!(events[3].step, 1400);
        assert!(events[3].summary.as_ref().unwrap().value.iter().any(|v| v.tag == "losses/model"));

        let csv = std::fs::read_to_string(dir.0.join("csv/train-episode-0007.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], "epoch,env_steps,time_ms,source,attempt,charts/eval_return,losses/model");
        assert_eq!(lines.len(), 3);
        assert!(lines[1].starts_with("0,1200,"), "{}", lines[1]);
        assert!(lines[1].ends_with(",-1000,"), "a missing value is an empty cell: {}", lines[1]);
        assert!(lines[2].ends_with(",0.5"), "{}", lines[2]);
    }

    #[test]
    fn a_restarted_recorder_keeps_the_rows_already_written() {
        let dir = Dir::new("restart");
        Recorder::new(&dir.0).record(&worker_epoch("3", 0, 3, None)).unwrap();
        Recorder::new(&dir.0).record(&worker_epoch("3", 1, 3, None)).unwrap();
        let csv = std::fs::read_to_string(dir.0.join("csv/train-episode-0003.csv")).unwrap();
        assert_eq!(csv.lines().count(), 3, "{csv}");
        assert_eq!(event_files(&dir.0.join("tensorboard/train/episode-0003")).len(), 2, "one event file each");
    }

    #[test]
    fn a_rerun_attempt_replaces_the_rows_of_the_lost_one() {
        let dir = Dir::new("attempt");
        let mut recorder = Recorder::new(&dir.0);
        for epoch in 0..3 {
            recorder.record(&worker_epoch("5", epoch, 4, None).tag("attempt", "111")).unwrap();
        }
        recorder.record(&worker_epoch("5", 0, 4, None).tag("attempt", "222")).unwrap();
        let csv = std::fs::read_to_string(dir.0.join("csv/train-episode-0005.csv")).unwrap();
        let rows: Vec<&str> = csv.lines().skip(1).collect();
        assert_eq!(rows.len(), 1, "{csv}");
        assert!(rows[0].contains(",w1,222,"), "{csv}");
    }

    #[test]
    fn a_table_refuses_rows_past_its_cap() {
        let dir = Dir::new("cap");
        let mut table = Table::open(dir.0.join("t.csv"), EPOCH_COLUMNS).unwrap();
        for index in 0..MAX_ROWS as u64 {
            table.rows.insert(index, BTreeMap::new());
        }
        assert!(table.set(MAX_ROWS as u64, BTreeMap::new()).is_err());
        assert!(table.set(0, BTreeMap::new()).is_ok(), "an existing row can still change");
    }

    #[test]
    fn names_from_the_network_stay_inside_the_record_dir() {
        let dir = Dir::new("names");
        let mut recorder = Recorder::new(&dir.0);
        let hostile = MetricsRecord::new("r", "worker", "../../w", "epoch")
            .tag("mode", "../../etc")
            .tag("episode", "x/../y")
            .tag("slot", "..")
            .value("charts/epoch", 0.0);
        recorder.record(&hostile).unwrap();
        assert!(dir.0.join("tensorboard/_._.._etc/_._.._w-slot-_.").is_dir());
        assert_eq!(safe_name(".."), "_.");
        assert_eq!(safe_name(""), "_");
        assert_eq!(safe_name("a/b c"), "a_b_c");
    }

    #[test]
    fn learner_stages_go_by_hyper_episodes_and_status_is_left_out() {
        let dir = Dir::new("learner");
        let mut recorder = Recorder::new(&dir.0);
        recorder.record(&MetricsRecord::new("r", "learner", "learner", "status").value("charts/stage", 0.0)).unwrap();
        assert!(!dir.0.join("tensorboard").exists());
        for stage in 0..2 {
            let stage_record = MetricsRecord::new("r", "learner", "learner", "stage")
                .value("charts/stage", stage as f64)
                .value("charts/hyper_episodes", 10.0 * (stage + 1) as f64)
                .value("losses/ppo", 1.5);
            recorder.record(&stage_record).unwrap();
        }
        let files = event_files(&dir.0.join("tensorboard/learner"));
        let steps: Vec<i64> = frames(&files[0]).iter().skip(1).map(|e| e.step).collect();
        assert_eq!(steps, vec![10, 20]);
        let csv = std::fs::read_to_string(dir.0.join("csv/learner.csv")).unwrap();
        assert!(csv.starts_with("stage,hyper_episodes,time_ms,source,losses/ppo\n0,10,"), "{csv}");
        assert_eq!(csv.lines().count(), 3);
    }
}
