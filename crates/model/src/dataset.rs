//! Datasets: per-task recordings of (s, a, s') at the control rate.
//!
//! On disk a dataset is a directory of `.npz` files, one per recording, each opened in Python
//! with `numpy.load(path)`:
//!
//! | array | dtype, shape | meaning |
//! |---|---|---|
//! | `state` | f8 [N, 3] | s_t = (u/width, v/height, area/(width·height)) |
//! | `action` | f8 [N, 3] | a_t, commanded velocity (x right, y away from the camera, z up), m/s |
//! | `next_state` | f8 [N, 3] | s_{t+1} |
//! | `tick` | i8 [N] | control tick of s_t |
//! | `segment` | i8 [N] | rows of one segment are consecutive ticks of one unbroken flight |
//! | `task` | str | the task's label, e.g. `cable-0.18m` |
//! | `cable_length_m` | f8 [] | the task's cable length, NaN where unknown |
//! | `control_period_s` | f8 [] | time between ticks |
//! | `schema_version` | i8 [] | [`DATASET_SCHEMA_VERSION`] |
//! | `source` | str | what produced it (`skyhook collect`, `skyhook dataset build <file>`) |
//!
//! Several files may carry the same task; they are merged on load. A writer rewrites its
//! file atomically (temporary file, fsync, rename) at most every
//! [`RecordingWriter::FLUSH_EVERY`], so a killed writer leaves a readable file missing at most
//! the last second.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use thiserror::Error;

use crate::npz::{self, Array, Elements, NpzError};

/// Version of the dataset layout above; files of another version are refused.
pub const DATASET_SCHEMA_VERSION: i64 = 1;
pub const STATE_DIM: usize = 3;
pub const ACTION_DIM: usize = 3;

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Npz { path: PathBuf, source: NpzError },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("{path}: row {row}: {reason}")]
    BadRow {
        path: PathBuf,
        row: usize,
        reason: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}: no .npz recordings in this directory")]
    Empty(PathBuf),
}

/// One control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub state: [f64; STATE_DIM],
    pub action: [f64; ACTION_DIM],
    pub next_state: [f64; STATE_DIM],
    pub tick: u64,
    pub segment: u64,
}

/// What a recording is of.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskLabel {
    pub name: String,
    pub cable_length_m: Option<f64>,
}

impl TaskLabel {
    /// The conventional label of a sim or lab task with a known cable: `cable-0.18m`.
    pub fn for_cable(cable_length_m: f64) -> Self {
        Self {
            name: format!("cable-{cable_length_m:.2}m"),
            cable_length_m: Some(cable_length_m),
        }
    }
}

/// One recording: a task's steps and where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    pub task: TaskLabel,
    pub control_period_s: f64,
    pub source: String,
    pub steps: Vec<Step>,
}

impl Recording {
    pub fn new(task: TaskLabel, control_period_s: f64, source: impl Into<String>) -> Self {
        Self {
            task,
            control_period_s,
            source: source.into(),
            steps: Vec::new(),
        }
    }

    /// Appends (s_t, a_t, s_{t+1}) of tick t; a tick that does not follow the previous one
    /// starts a new segment.
    pub fn push_transition(
        &mut self,
        tick: u64,
        state: [f64; 3],
        action: [f64; 3],
        next_state: [f64; 3],
    ) {
        self.steps
            .push(self.next_step(tick, state, action, next_state));
    }

    /// The step that `push_transition` would append.
    pub fn next_step(
        &self,
        tick: u64,
        state: [f64; 3],
        action: [f64; 3],
        next_state: [f64; 3],
    ) -> Step {
        let segment = match self.steps.last() {
            Some(last) if last.tick + 1 == tick => last.segment,
            Some(last) => last.segment + 1,
            None => 0,
        };
        Step {
            state,
            action,
            next_state,
            tick,
            segment,
        }
    }

    fn to_arrays(&self) -> BTreeMap<String, Array> {
        let n = self.steps.len();
        let flat =
            |f: &dyn Fn(&Step) -> [f64; 3]| -> Vec<f64> { self.steps.iter().flat_map(f).collect() };
        let mut a = BTreeMap::new();
        a.insert(
            "state".into(),
            Array::f64(vec![n, STATE_DIM], flat(&|s| s.state)),
        );
        a.insert(
            "action".into(),
            Array::f64(vec![n, ACTION_DIM], flat(&|s| s.action)),
        );
        a.insert(
            "next_state".into(),
            Array::f64(vec![n, STATE_DIM], flat(&|s| s.next_state)),
        );
        a.insert(
            "tick".into(),
            Array::i64(vec![n], self.steps.iter().map(|s| s.tick as i64).collect()),
        );
        a.insert(
            "segment".into(),
            Array::i64(
                vec![n],
                self.steps.iter().map(|s| s.segment as i64).collect(),
            ),
        );
        a.insert("task".into(), Array::text(&self.task.name));
        a.insert(
            "cable_length_m".into(),
            Array::scalar_f64(self.task.cable_length_m.unwrap_or(f64::NAN)),
        );
        a.insert(
            "control_period_s".into(),
            Array::scalar_f64(self.control_period_s),
        );
        a.insert(
            "schema_version".into(),
            Array::scalar_i64(DATASET_SCHEMA_VERSION),
        );
        a.insert("source".into(), Array::text(&self.source));
        a
    }

    /// Writes the recording atomically: readers see the old file or the new one, never half.
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        let io = |source| DatasetError::Io {
            path: path.to_path_buf(),
            source,
        };
        let tmp = temporary_path(path);
        {
            let file = File::create(&tmp).map_err(io)?;
            let mut out = BufWriter::new(file);
            npz::write_npz(&mut out, &self.to_arrays()).map_err(|source| DatasetError::Npz {
                path: path.to_path_buf(),
                source,
            })?;
            let file = out.into_inner().map_err(|e| io(e.into_error()))?;
            file.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            // Make the rename itself durable.
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    }

    /// Reads and checks one recording file.
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let file = File::open(path).map_err(|source| DatasetError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let arrays =
            npz::read_npz(std::io::BufReader::new(file)).map_err(|source| DatasetError::Npz {
                path: path.to_path_buf(),
                source,
            })?;
        Self::from_arrays(path, &arrays)
    }

    fn from_arrays(path: &Path, arrays: &BTreeMap<String, Array>) -> Result<Self, DatasetError> {
        let arrays = RecordingArrays { path, arrays };
        arrays.check_schema_version()?;
        let task = arrays.task()?;
        let control_period_s = arrays.control_period_s()?;
        let columns = arrays.step_columns()?;
        let mut steps = Vec::with_capacity(columns.rows());
        for row in 0..columns.rows() {
            steps.push(columns.step(path, row)?);
        }
        Ok(Self {
            task,
            control_period_s,
            source: arrays.text("source")?,
            steps,
        })
    }
}

/// The arrays of one recording file, read by name: an array that is missing or of the wrong
/// kind or shape is an error that names the file and the array.
struct RecordingArrays<'a> {
    path: &'a Path,
    arrays: &'a BTreeMap<String, Array>,
}

impl<'a> RecordingArrays<'a> {
    fn invalid(&self, reason: String) -> DatasetError {
        DatasetError::Invalid {
            path: self.path.to_path_buf(),
            reason,
        }
    }

    fn get(&self, name: &str) -> Result<&'a Array, DatasetError> {
        self.arrays
            .get(name)
            .ok_or_else(|| self.invalid(format!("array {name:?} is missing")))
    }

    fn text(&self, name: &str) -> Result<String, DatasetError> {
        match &self.get(name)?.elements {
            Elements::Text(s) => Ok(s.clone()),
            _ => Err(self.invalid(format!("{name:?} must be a string"))),
        }
    }

    fn scalar(&self, name: &str) -> Result<f64, DatasetError> {
        scalar_f64(self.get(name)?)
            .ok_or_else(|| self.invalid(format!("{name:?} must be a 0-d float")))
    }

    /// A float array of shape `[N, cols]`, its rows one after the other.
    fn matrix(&self, name: &str, cols: usize) -> Result<&'a [f64], DatasetError> {
        let a = self.get(name)?;
        match (&a.elements, a.shape.as_slice()) {
            (Elements::F64(v), [_, c]) if *c == cols => Ok(v.as_slice()),
            _ => Err(self.invalid(format!(
                "{name:?} must be a float array of shape [N, {cols}], got shape {:?}",
                a.shape
            ))),
        }
    }

    /// An integer array of shape `[N]`.
    fn vector(&self, name: &str) -> Result<&'a [i64], DatasetError> {
        let a = self.get(name)?;
        match (&a.elements, a.shape.as_slice()) {
            (Elements::I64(v), [_]) => Ok(v.as_slice()),
            _ => Err(self.invalid(format!(
                "{name:?} must be an integer array of shape [N], got shape {:?}",
                a.shape
            ))),
        }
    }

    /// Refuses a file of another layout than the one this build reads.
    fn check_schema_version(&self) -> Result<(), DatasetError> {
        let version = scalar_i64(self.get("schema_version")?)
            .ok_or_else(|| self.invalid("schema_version must be a 0-d integer".into()))?;
        if version != DATASET_SCHEMA_VERSION {
            return Err(self.invalid(format!(
                "dataset schema version {version}, this build reads {DATASET_SCHEMA_VERSION}"
            )));
        }
        Ok(())
    }

    /// The task's label: a name that is not blank, and a cable length that is positive, or
    /// NaN where it is unknown.
    fn task(&self) -> Result<TaskLabel, DatasetError> {
        let name = self.text("task")?;
        if name.trim().is_empty() {
            return Err(self.invalid("the task label is empty".into()));
        }
        let cable = self.scalar("cable_length_m")?;
        let cable_length_m = if cable.is_nan() {
            None
        } else if cable.is_finite() && cable > 0.0 {
            Some(cable)
        } else {
            return Err(self.invalid(format!(
                "cable_length_m must be positive or NaN, got {cable}"
            )));
        };
        Ok(TaskLabel {
            name,
            cable_length_m,
        })
    }

    fn control_period_s(&self) -> Result<f64, DatasetError> {
        let control_period_s = self.scalar("control_period_s")?;
        if !(control_period_s.is_finite() && control_period_s > 0.0) {
            return Err(self.invalid(format!(
                "control_period_s must be positive, got {control_period_s}"
            )));
        }
        Ok(control_period_s)
    }

    /// The per-step arrays, each with as many rows as `tick`.
    fn step_columns(&self) -> Result<StepColumns<'a>, DatasetError> {
        let columns = StepColumns {
            state: self.matrix("state", STATE_DIM)?,
            action: self.matrix("action", ACTION_DIM)?,
            next_state: self.matrix("next_state", STATE_DIM)?,
            tick: self.vector("tick")?,
            segment: self.vector("segment")?,
        };
        let n = columns.rows();
        for (name, rows) in [
            ("state", columns.state.len() / STATE_DIM),
            ("action", columns.action.len() / ACTION_DIM),
            ("next_state", columns.next_state.len() / STATE_DIM),
            ("segment", columns.segment.len()),
        ] {
            if rows != n {
                return Err(self.invalid(format!("{name:?} has {rows} rows, \"tick\" has {n}")));
            }
        }
        Ok(columns)
    }
}

/// The per-step arrays of one recording, of equal row counts: row `i` of each is step `i`.
struct StepColumns<'a> {
    state: &'a [f64],
    action: &'a [f64],
    next_state: &'a [f64],
    tick: &'a [i64],
    segment: &'a [i64],
}

impl StepColumns<'_> {
    fn rows(&self) -> usize {
        self.tick.len()
    }

    /// Step `row`, refused (naming the file `path` and the row) where its tick or segment is
    /// negative, a value is not finite or a blob area is negative.
    fn step(&self, path: &Path, row: usize) -> Result<Step, DatasetError> {
        let bad = |reason: String| DatasetError::BadRow {
            path: path.to_path_buf(),
            row,
            reason,
        };
        let take3 = |m: &[f64]| -> [f64; 3] { [m[3 * row], m[3 * row + 1], m[3 * row + 2]] };
        let step = Step {
            state: take3(self.state),
            action: take3(self.action),
            next_state: take3(self.next_state),
            tick: u64::try_from(self.tick[row])
                .map_err(|_| bad(format!("negative tick {}", self.tick[row])))?,
            segment: u64::try_from(self.segment[row])
                .map_err(|_| bad(format!("negative segment {}", self.segment[row])))?,
        };
        for (name, values) in [
            ("state", step.state),
            ("action", step.action),
            ("next_state", step.next_state),
        ] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!("{name}[{i}] is {}", values[i])));
            }
        }
        if step.state[2] < 0.0 || step.next_state[2] < 0.0 {
            return Err(bad("negative blob area".into()));
        }
        Ok(step)
    }
}

fn scalar_f64(a: &Array) -> Option<f64> {
    match (&a.elements, a.shape.is_empty()) {
        (Elements::F64(v), true) => v.first().copied(),
        _ => None,
    }
}

fn scalar_i64(a: &Array) -> Option<i64> {
    match (&a.elements, a.shape.is_empty()) {
        (Elements::I64(v), true) => v.first().copied(),
        _ => None,
    }
}

fn temporary_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

/// One task's data, merged from all its recordings.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    pub label: TaskLabel,
    pub steps: Vec<Step>,
    /// The files it came from.
    pub files: Vec<PathBuf>,
}

/// A set of tasks, ordered by task name.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub control_period_s: f64,
    pub tasks: Vec<Task>,
}

impl Dataset {
    /// Loads every `.npz` file in `dir` (not recursing), merging recordings of the same task.
    /// Refuses empty tasks, conflicting labels and mixed control periods.
    pub fn load_dir(dir: &Path) -> Result<Self, DatasetError> {
        let entries = std::fs::read_dir(dir).map_err(|source| DatasetError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "npz"))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(DatasetError::Empty(dir.to_path_buf()));
        }
        let recordings = files
            .iter()
            .map(|f| Recording::load(f).map(|r| (f.clone(), r)))
            .collect::<Result<Vec<_>, _>>()?;
        Self::from_recordings(recordings)
    }

    pub fn from_recordings(recordings: Vec<(PathBuf, Recording)>) -> Result<Self, DatasetError> {
        let mut tasks: BTreeMap<String, Task> = BTreeMap::new();
        let mut period: Option<(f64, PathBuf)> = None;
        for (path, rec) in recordings {
            let invalid = |reason: String| DatasetError::Invalid {
                path: path.clone(),
                reason,
            };
            if rec.steps.is_empty() {
                return Err(invalid(format!("task {:?} has no rows", rec.task.name)));
            }
            match &period {
                Some((p, first)) if (p - rec.control_period_s).abs() > 1e-9 => {
                    return Err(invalid(format!(
                        "control period {} s, but {} has {} s",
                        rec.control_period_s,
                        first.display(),
                        p
                    )))
                }
                None => period = Some((rec.control_period_s, path.clone())),
                _ => {}
            }
            let task = tasks.entry(rec.task.name.clone()).or_insert_with(|| Task {
                label: rec.task.clone(),
                steps: Vec::new(),
                files: Vec::new(),
            });
            if task.label.cable_length_m != rec.task.cable_length_m {
                return Err(invalid(format!(
                    "task {:?} has cable length {:?} here but {:?} in {}",
                    rec.task.name,
                    rec.task.cable_length_m,
                    task.label.cable_length_m,
                    task.files[0].display()
                )));
            }
            // Segments of different files never join.
            let offset = task.steps.iter().map(|s| s.segment + 1).max().unwrap_or(0);
            task.steps.extend(rec.steps.iter().map(|s| Step {
                segment: s.segment + offset,
                ..*s
            }));
            task.files.push(path);
        }
        Ok(Self {
            control_period_s: period.map(|(p, _)| p).unwrap_or(0.25),
            tasks: tasks.into_values().collect(),
        })
    }

    pub fn transitions(&self) -> usize {
        self.tasks.iter().map(|t| t.steps.len()).sum()
    }
}

/// Appends steps to one recording file, rewriting it atomically at most every
/// [`Self::FLUSH_EVERY`] so that a crash loses at most that much.
pub struct RecordingWriter {
    path: PathBuf,
    recording: Recording,
    last_flush: Instant,
    dirty: bool,
}

impl RecordingWriter {
    pub const FLUSH_EVERY: Duration = Duration::from_secs(1);

    /// Starts a recording; the file exists (empty) from the start.
    pub fn create(path: &Path, recording: Recording) -> Result<Self, DatasetError> {
        let writer = Self {
            path: path.to_path_buf(),
            recording,
            last_flush: Instant::now(),
            dirty: false,
        };
        writer.recording.save(&writer.path)?;
        Ok(writer)
    }

    /// Appends a transition (see [`Recording::push_transition`]).
    pub fn push_transition(
        &mut self,
        tick: u64,
        state: [f64; 3],
        action: [f64; 3],
        next_state: [f64; 3],
    ) -> Result<(), DatasetError> {
        let step = self.recording.next_step(tick, state, action, next_state);
        self.push(step)
    }

    pub fn push(&mut self, step: Step) -> Result<(), DatasetError> {
        self.recording.steps.push(step);
        self.dirty = true;
        if self.last_flush.elapsed() >= Self::FLUSH_EVERY {
            self.flush()?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), DatasetError> {
        if self.dirty {
            self.recording.save(&self.path)?;
            self.dirty = false;
        }
        self.last_flush = Instant::now();
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.recording.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.recording.steps.is_empty()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Flushes and returns the recording.
    pub fn finish(mut self) -> Result<Recording, DatasetError> {
        self.flush()?;
        Ok(self.recording)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn step(i: u64) -> Step {
        let x = i as f64 * 0.01;
        Step {
            state: [0.5 + x, 0.5, 7e-4],
            action: [0.1, -0.2, 0.0],
            next_state: [0.51 + x, 0.5, 7e-4],
            tick: i,
            segment: 0,
        }
    }

    fn recording(n: u64) -> Recording {
        let mut r = Recording::new(TaskLabel::for_cable(0.18), 0.25, "test");
        r.steps = (0..n).map(step).collect();
        r
    }

    #[test]
    fn a_recording_round_trips() {
        let dir = tempdir();
        let path = dir.join("a.npz");
        let r = recording(10);
        r.save(&path).unwrap();
        assert_eq!(Recording::load(&path).unwrap(), r);
        assert!(!temporary_path(&path).exists());
    }

    #[test]
    fn recordings_of_one_task_merge_without_joining_segments() {
        let dir = tempdir();
        recording(5).save(&dir.join("a.npz")).unwrap();
        recording(7).save(&dir.join("b.npz")).unwrap();
        let mut other = recording(3);
        other.task = TaskLabel::for_cable(0.30);
        other.save(&dir.join("c.npz")).unwrap();
        let d = Dataset::load_dir(&dir).unwrap();
        assert_eq!(d.tasks.len(), 2);
        assert_eq!(d.tasks[0].label.name, "cable-0.18m");
        assert_eq!(d.tasks[0].steps.len(), 12);
        assert_eq!(d.tasks[0].steps[4].segment, 0);
        assert_eq!(d.tasks[0].steps[5].segment, 1);
        assert_eq!(d.transitions(), 15);
    }

    #[test]
    fn a_nan_row_is_refused_with_file_and_row() {
        let dir = tempdir();
        let path = dir.join("nan.npz");
        let mut r = recording(6);
        r.steps[4].action[1] = f64::NAN;
        r.save(&path).unwrap();
        let err = Recording::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("nan.npz") && err.contains("row 4") && err.contains("action[1]"),
            "{err}"
        );
    }

    #[test]
    fn mismatched_dimensions_are_refused() {
        let dir = tempdir();
        let path = dir.join("dims.npz");
        let mut arrays = recording(4).to_arrays();
        arrays.insert("action".into(), Array::f64(vec![4, 2], vec![0.0; 8]));
        let mut f = File::create(&path).unwrap();
        let mut c = std::io::Cursor::new(Vec::new());
        npz::write_npz(&mut c, &arrays).unwrap();
        f.write_all(c.get_ref()).unwrap();
        let err = Recording::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("dims.npz") && err.contains("\"action\"") && err.contains("[N, 3]"),
            "{err}"
        );
    }

    #[test]
    fn an_empty_task_is_refused() {
        let dir = tempdir();
        recording(0).save(&dir.join("empty.npz")).unwrap();
        let err = Dataset::load_dir(&dir).unwrap_err().to_string();
        assert!(
            err.contains("empty.npz") && err.contains("no rows"),
            "{err}"
        );
    }

    #[test]
    fn a_truncated_file_is_refused_with_its_name() {
        let dir = tempdir();
        let path = dir.join("cut.npz");
        recording(50).save(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 40]).unwrap();
        let err = Recording::load(&path).unwrap_err().to_string();
        assert!(err.contains("cut.npz"), "{err}");
    }

    #[test]
    fn the_writer_keeps_a_readable_file_while_recording() {
        let dir = tempdir();
        let path = dir.join("live.npz");
        let mut w = RecordingWriter::create(&path, recording(0)).unwrap();
        assert_eq!(Recording::load(&path).unwrap().steps.len(), 0);
        for i in 0..5 {
            w.push(step(i)).unwrap();
        }
        w.flush().unwrap();
        // A reader in the middle of a recording sees everything up to the last flush.
        assert_eq!(Recording::load(&path).unwrap().steps.len(), 5);
        w.push(step(5)).unwrap();
        let r = w.finish().unwrap();
        assert_eq!(Recording::load(&path).unwrap(), r);
    }

    pub(crate) fn tempdir() -> PathBuf {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let dir = std::env::temp_dir().join(format!(
            "skyhook-model-test-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}
