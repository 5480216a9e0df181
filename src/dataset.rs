//! The aggregated data set `dataset.csv`: one transition (s_k, u_k, s_k+1) per row with
//! its iteration, episode and step, columns named after the task's joints, points and
//! actuators. The logger appends; the trainer and the runner read.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::model::data::Transitions;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    #[error("{path}: header does not match this task: expected {expected} columns `{first}`..., found `{found}`")]
    Header {
        path: PathBuf,
        expected: usize,
        first: String,
        found: String,
    },
    #[error("{path}: row {row}: {why}")]
    Row {
        path: PathBuf,
        row: usize,
        why: String,
    },
}

/// One transition with its place in the run.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub iteration: i32,
    pub episode: i32,
    pub step: i64,
    pub x: Vec<f64>,
    pub u: Vec<f64>,
    pub x_next: Vec<f64>,
}

/// The header of a data set with these state and action names.
pub fn header(state_names: &[String], action_names: &[String]) -> Vec<String> {
    let mut h = vec!["iteration".into(), "episode".into(), "step".into()];
    h.extend(state_names.iter().cloned());
    h.extend(action_names.iter().cloned());
    h.extend(state_names.iter().map(|n| format!("next_{n}")));
    h
}

/// Appends rows to `dataset.csv`; writes the header when the file is new and checks it
/// when the file exists.
pub struct DatasetWriter {
    path: PathBuf,
    file: BufWriter<File>,
    columns: usize,
}

impl DatasetWriter {
    pub fn open(path: &Path, header: &[String]) -> Result<DatasetWriter, DatasetError> {
        let io = |source| DatasetError::Io {
            path: path.to_path_buf(),
            source,
        };
        let exists = path.exists() && std::fs::metadata(path).map_err(io)?.len() > 0;
        if exists {
            let mut r = csv::Reader::from_path(path).map_err(|source| DatasetError::Csv {
                path: path.to_path_buf(),
                source,
            })?;
            let found = r.headers().map_err(|source| DatasetError::Csv {
                path: path.to_path_buf(),
                source,
            })?;
            if found.iter().ne(header.iter().map(String::as_str)) {
                return Err(DatasetError::Header {
                    path: path.to_path_buf(),
                    expected: header.len(),
                    first: header.iter().take(4).cloned().collect::<Vec<_>>().join(","),
                    found: found.iter().take(4).collect::<Vec<_>>().join(","),
                });
            }
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io)?;
        let mut w = DatasetWriter {
            path: path.to_path_buf(),
            file: BufWriter::new(file),
            columns: header.len(),
        };
        if !exists {
            w.write_record(header.iter().map(String::as_str))?;
        }
        Ok(w)
    }

    fn write_record<'a>(
        &mut self,
        fields: impl Iterator<Item = &'a str>,
    ) -> Result<(), DatasetError> {
        let mut line = String::new();
        for (i, f) in fields.enumerate() {
            if i > 0 {
                line.push(',');
            }
            line.push_str(f);
        }
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .map_err(|source| DatasetError::Io {
                path: self.path.clone(),
                source,
            })
    }

    /// Appends one row (buffered; see `sync`).
    pub fn append(&mut self, row: &Row) -> Result<(), DatasetError> {
        let values: Vec<f64> = row
            .x
            .iter()
            .chain(&row.u)
            .chain(&row.x_next)
            .copied()
            .collect();
        self.append_values(row.iteration, row.episode, row.step, &values)
    }

    /// Appends a row of the three keys and `values` (buffered; see `sync`): the form of
    /// both `dataset.csv` and `substates.csv`.
    pub fn append_values(
        &mut self,
        iteration: i32,
        episode: i32,
        step: i64,
        values: &[f64],
    ) -> Result<(), DatasetError> {
        let n = 3 + values.len();
        if n != self.columns {
            return Err(DatasetError::Row {
                path: self.path.clone(),
                row: 0,
                why: format!("{n} values for {} columns", self.columns),
            });
        }
        let mut fields: Vec<String> = Vec::with_capacity(n);
        fields.push(iteration.to_string());
        fields.push(episode.to_string());
        fields.push(step.to_string());
        fields.extend(values.iter().map(|&v| format_f64(v)));
        self.write_record(fields.iter().map(String::as_str))
    }

    /// Flushes and fsyncs: after this returns the rows survive a crash.
    pub fn sync(&mut self) -> Result<(), DatasetError> {
        let io = |source| DatasetError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.flush().map_err(io)?;
        self.file.get_ref().sync_all().map_err(io)
    }
}

/// Shortest text that reads back to the same f64 (deterministic across runs).
pub fn format_f64(v: f64) -> String {
    if v.is_finite() {
        let s = format!("{v:?}");
        s
    } else {
        "NaN".into()
    }
}

/// Reads every row of a data set.
pub fn read_rows(
    path: &Path,
    state_dim: usize,
    action_dim: usize,
) -> Result<Vec<Row>, DatasetError> {
    let rows = read_keyed(path, 3 + 2 * state_dim + action_dim)?;
    Ok(rows
        .into_iter()
        .map(|(iteration, episode, step, vals)| Row {
            iteration,
            episode,
            step,
            x: vals[..state_dim].to_vec(),
            u: vals[state_dim..state_dim + action_dim].to_vec(),
            x_next: vals[state_dim + action_dim..].to_vec(),
        })
        .collect())
}

/// The header of `substates.csv`: the keys of the period (its step is the transition's
/// of `dataset.csv`), where in the period the sample lies, and the state.
pub fn substates_header(state_names: &[String]) -> Vec<String> {
    let mut h = vec![
        "iteration".into(),
        "episode".into(),
        "step".into(),
        "fraction".into(),
    ];
    h.extend(state_names.iter().cloned());
    h
}

/// The states sampled inside each control period, by (iteration, episode, step), each
/// with its fraction of the period, in the file's order.
pub type Substates = std::collections::BTreeMap<(i32, i32, i64), Vec<(f64, Vec<f64>)>>;

/// Reads `substates.csv`.
pub fn read_substates(path: &Path, state_dim: usize) -> Result<Substates, DatasetError> {
    let mut out = Substates::new();
    for (iteration, episode, step, vals) in read_keyed(path, 4 + state_dim)? {
        out.entry((iteration, episode, step))
            .or_default()
            .push((vals[0], vals[1..].to_vec()));
    }
    Ok(out)
}

/// The transitions that start inside a control period: for each period k of `rows`
/// whose next period k+1 is there too, and each fraction f sampled in both, the row from
/// the state at k + f to the state at k + 1 + f. Its action is the two commands it spans
/// weighted by time, (1 − f)·u_k + f·u_k+1 (exact for the torques' impulse). Rows keep
/// their period's keys, so the training window and the failed-episode copies treat
/// them as their period's. Periods without samples add nothing.
pub fn substate_rows(rows: &[Row], subs: &Substates) -> Vec<Row> {
    let by_key: std::collections::HashMap<(i32, i32, i64), &Row> = rows
        .iter()
        .map(|r| ((r.iteration, r.episode, r.step), r))
        .collect();
    let mut out = Vec::new();
    for a in rows {
        let Some(b) = by_key.get(&(a.iteration, a.episode, a.step + 1)) else {
            continue;
        };
        let (Some(here), Some(there)) = (
            subs.get(&(a.iteration, a.episode, a.step)),
            subs.get(&(a.iteration, a.episode, a.step + 1)),
        ) else {
            continue;
        };
        for (f, x) in here {
            let Some((_, x_next)) = there.iter().find(|(g, _)| (g - f).abs() < 1e-9) else {
                continue;
            };
            if x.len() != a.x.len() || x_next.len() != a.x.len() || !(*f > 0.0 && *f < 1.0) {
                continue;
            }
            out.push(Row {
                iteration: a.iteration,
                episode: a.episode,
                step: a.step,
                x: x.clone(),
                u: a.u
                    .iter()
                    .zip(&b.u)
                    .map(|(p, q)| (1.0 - f) * p + f * q)
                    .collect(),
                x_next: x_next.clone(),
            });
        }
    }
    out
}

/// A row of the three keys (iteration, episode, step) and its numbers.
type Keyed = (i32, i32, i64, Vec<f64>);

/// Reads a CSV of the three keys and `want` − 3 numbers.
fn read_keyed(path: &Path, want: usize) -> Result<Vec<Keyed>, DatasetError> {
    let csv_err = |source| DatasetError::Csv {
        path: path.to_path_buf(),
        source,
    };
    let mut r = csv::Reader::from_path(path).map_err(csv_err)?;
    let hdr = r.headers().map_err(csv_err)?.clone();
    if hdr.len() != want {
        return Err(DatasetError::Header {
            path: path.to_path_buf(),
            expected: want,
            first: "iteration,episode,step".into(),
            found: hdr.iter().take(4).collect::<Vec<_>>().join(","),
        });
    }
    let mut rows = Vec::new();
    for (k, rec) in r.records().enumerate() {
        let rec = rec.map_err(csv_err)?;
        let bad = |why: String| DatasetError::Row {
            path: path.to_path_buf(),
            row: k + 1,
            why,
        };
        if rec.len() != want {
            return Err(bad(format!("{} fields, expected {want}", rec.len())));
        }
        let int = |i: usize| -> Result<i64, DatasetError> {
            rec[i]
                .parse::<i64>()
                .map_err(|e| bad(format!("column {}: {e}", &hdr[i])))
        };
        let mut vals = Vec::with_capacity(want - 3);
        for i in 3..want {
            let v: f64 = rec[i]
                .parse()
                .map_err(|e| bad(format!("column {}: {e}", &hdr[i])))?;
            vals.push(v);
        }
        rows.push((int(0)? as i32, int(1)? as i32, int(2)?, vals));
    }
    Ok(rows)
}

/// The rows of the `iterations` × `per_iteration` most recent episodes, in their order:
/// the training window when the model is refitted after every episode
/// ([`crate::config::Refit::Episode`]). An episode's position is
/// `iteration × per_iteration + episode`; the initial data (iteration 0) sits wholly at
/// position `per_iteration − 1`, so it counts as one iteration, as in the per-iteration
/// window. The window ends at the newest position present, so at an iteration's first
/// episode it holds exactly the `iterations` most recent iterations.
pub fn episode_window(rows: &[Row], iterations: usize, per_iteration: usize) -> Vec<Row> {
    let e = per_iteration.max(1) as i64;
    let position = |r: &Row| {
        if r.iteration <= 0 {
            e - 1
        } else {
            r.iteration as i64 * e + r.episode as i64
        }
    };
    let Some(newest) = rows.iter().map(position).max() else {
        return Vec::new();
    };
    let span = iterations as i64 * e;
    rows.iter()
        .filter(|r| position(r) > newest - span)
        .cloned()
        .collect()
}

/// Appends the rows of every failed MPC episode (iteration ≥ 1) `copies` − 1 more times,
/// in their order, after all the rows (`[model] failed_episode_copies`): in training they
/// then count `copies` times. `failed` is given an episode's last row (its highest step)
/// and its number of rows and says whether it failed; the initial data (iteration 0) is
/// never repeated. Returns the number of failed episodes and the rows added.
pub fn repeat_failed_episodes(
    rows: &mut Vec<Row>,
    copies: usize,
    failed: impl Fn(&Row, usize) -> bool,
) -> (usize, usize) {
    if copies <= 1 {
        return (0, 0);
    }
    // Per MPC episode: its highest step's row (the later one on a tie) and its row count.
    // An episode's rows are not always contiguous in the file, so they are keyed.
    let mut last: std::collections::BTreeMap<(i32, i32), (usize, usize)> = Default::default();
    for (j, r) in rows.iter().enumerate().filter(|(_, r)| r.iteration >= 1) {
        let e = last.entry((r.iteration, r.episode)).or_insert((j, 0));
        if r.step >= rows[e.0].step {
            e.0 = j;
        }
        e.1 += 1;
    }
    let failed: std::collections::BTreeSet<(i32, i32)> = last
        .into_iter()
        .filter_map(|(key, (j, n))| failed(&rows[j], n).then_some(key))
        .collect();
    let extra: Vec<Row> = rows
        .iter()
        .filter(|r| failed.contains(&(r.iteration, r.episode)))
        .cloned()
        .collect();
    for _ in 1..copies {
        rows.extend_from_slice(&extra);
    }
    (failed.len(), extra.len() * (copies - 1))
}

/// Rows as the model's training set (f32). Rows with non-finite values are skipped.
pub fn to_transitions(rows: &[Row], state_dim: usize, action_dim: usize) -> Transitions {
    let mut t = Transitions::new(state_dim, action_dim);
    for r in rows {
        if r.x
            .iter()
            .chain(&r.u)
            .chain(&r.x_next)
            .all(|v| v.is_finite())
        {
            let x: Vec<f32> = r.x.iter().map(|&v| v as f32).collect();
            let u: Vec<f32> = r.u.iter().map(|&v| v as f32).collect();
            let xn: Vec<f32> = r.x_next.iter().map(|&v| v as f32).collect();
            // Rows of the wrong width were rejected when read; push only checks that again.
            let _ = t.push(&x, &u, &xn, r.iteration);
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(iteration: i32, episode: i32, step: i64, x: f64, u: f64) -> Row {
        Row {
            iteration,
            episode,
            step,
            x: vec![x],
            u: vec![u],
            x_next: vec![x + 1.0],
        }
    }

    /// A sample at k + f and the one at k + 1 + f make a row, its action the commands
    /// weighted by time; a period without a next period, without samples on either side,
    /// or whose fraction is not sampled in the next one makes none.
    #[test]
    fn substate_rows_pair_each_sample_with_the_next_periods() {
        let rows = vec![
            row(1, 0, 0, 0.0, 2.0),
            row(1, 0, 1, 1.0, 4.0),
            row(1, 0, 2, 2.0, 8.0),
            row(1, 0, 3, 3.0, 16.0),
            row(1, 1, 0, 0.0, 1.0),
        ];
        let mut subs = Substates::new();
        let s = |f: f64, v: f64| (f, vec![v]);
        subs.insert((1, 0, 0), vec![s(0.25, 0.25), s(0.5, 0.5)]);
        subs.insert((1, 0, 1), vec![s(0.25, 1.25), s(0.5, 1.5)]);
        subs.insert((1, 0, 2), vec![s(0.75, 2.75)]);
        subs.insert((1, 0, 3), vec![s(0.75, 3.75)]);
        // Episode 1 has samples but only one period.
        subs.insert((1, 1, 0), vec![s(0.5, 0.5)]);
        let got = substate_rows(&rows, &subs);
        let made = |step: i64, x: f64, u: f64, x_next: f64| Row {
            iteration: 1,
            episode: 0,
            step,
            x: vec![x],
            u: vec![u],
            x_next: vec![x_next],
        };
        let want = vec![
            made(0, 0.25, 0.75 * 2.0 + 0.25 * 4.0, 1.25),
            made(0, 0.5, 3.0, 1.5),
            // Period 1 → 2: 0.25 and 0.5 are not sampled in period 2.
            made(2, 2.75, 0.25 * 8.0 + 0.75 * 16.0, 3.75),
        ];
        assert_eq!(got, want);
        assert!(substate_rows(&rows, &Substates::new()).is_empty());
    }

    #[test]
    fn substates_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("substates.csv");
        let h = substates_header(&["q_a".into(), "qd_a".into()]);
        assert_eq!(h[..4], ["iteration", "episode", "step", "fraction"]);
        let mut w = DatasetWriter::open(&path, &h).unwrap();
        w.append_values(2, 1, 7, &[0.2, 1.0 / 3.0, -1e-7]).unwrap();
        w.append_values(2, 1, 7, &[0.4, 2.0, 3.0]).unwrap();
        assert!(
            w.append_values(2, 1, 8, &[0.4, 2.0]).is_err(),
            "a value short"
        );
        w.sync().unwrap();
        let got = read_substates(&path, 2).unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(
            got[&(2, 1, 7)],
            vec![(0.2, vec![1.0 / 3.0, -1e-7]), (0.4, vec![2.0, 3.0])]
        );
        assert!(read_substates(&path, 3).is_err(), "the wrong width");
    }

    #[test]
    fn round_trip_and_header_check() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dataset.csv");
        let h = header(&["q_a".into(), "qd_a".into()], &["u_m".into()]);
        let row = Row {
            iteration: 2,
            episode: 1,
            step: 7,
            x: vec![0.1, -1e-7],
            u: vec![3.25],
            x_next: vec![1.0 / 3.0, f64::MIN_POSITIVE],
        };
        {
            let mut w = DatasetWriter::open(&path, &h).unwrap();
            w.append(&row).unwrap();
            w.sync().unwrap();
        }
        {
            let mut w = DatasetWriter::open(&path, &h).unwrap();
            w.append(&row).unwrap();
            w.sync().unwrap();
        }
        let rows = read_rows(&path, 2, 1).unwrap();
        assert_eq!(rows, vec![row.clone(), row]);
        let other = header(&["q_b".into(), "qd_b".into()], &["u_m".into()]);
        assert!(matches!(
            DatasetWriter::open(&path, &other),
            Err(DatasetError::Header { .. })
        ));
    }

    /// (iteration, episode) pairs of the rows `episode_window` keeps.
    fn kept(rows: &[Row], iterations: usize, per_iteration: usize) -> Vec<(i32, i32)> {
        let mut v: Vec<(i32, i32)> = episode_window(rows, iterations, per_iteration)
            .iter()
            .map(|r| (r.iteration, r.episode))
            .collect();
        v.dedup();
        v
    }

    #[test]
    fn failed_episodes_are_repeated_and_the_initial_data_is_not() {
        let row = |iteration, episode, step, x| Row {
            iteration,
            episode,
            step,
            x: vec![x],
            u: vec![0.0],
            x_next: vec![x],
        };
        // Initial data (iteration 0, one episode); iteration 1: episode 0 fails (its last
        // state is 9), episode 1 succeeds (its last state is 0). Episode 0's rows are
        // interleaved with episode 1's, with its last step first.
        let mut rows = vec![
            row(0, 0, 0, 9.0),
            row(1, 0, 1, 9.0),
            row(1, 1, 0, 5.0),
            row(1, 0, 0, 3.0),
            row(1, 1, 1, 0.0),
        ];
        let failed = |last: &Row, _rows: usize| last.x_next[0] > 1.0;
        let original = rows.clone();
        assert_eq!(repeat_failed_episodes(&mut rows, 1, failed), (0, 0));
        assert_eq!(rows, original);
        assert_eq!(repeat_failed_episodes(&mut rows, 3, failed), (1, 4));
        // Episode (1, 0)'s two rows twice more, in their order in the data.
        let mut expected = original.clone();
        for _ in 0..2 {
            expected.push(original[1].clone());
            expected.push(original[3].clone());
        }
        assert_eq!(rows, expected);
    }

    #[test]
    fn the_episode_window_slides_by_one_episode() {
        let row = |iteration, episode| Row {
            iteration,
            episode,
            step: 0,
            x: vec![0.0],
            u: vec![0.0],
            x_next: vec![0.0],
        };
        // Initial data (iteration 0, 15 episodes), then iterations 1..=3 of 2 episodes
        // and the first episode of iteration 4.
        let mut rows: Vec<Row> = (0..15).map(|e| row(0, e)).collect();
        for it in 1..=3 {
            rows.extend((0..2).map(|e| row(it, e)));
        }
        rows.push(row(4, 0));
        // Two iterations' worth (4 episodes) ending at (4, 0).
        assert_eq!(kept(&rows, 2, 2), vec![(2, 1), (3, 0), (3, 1), (4, 0)]);
        // Up to the end of iteration 3 (an iteration's first refit): exactly iterations
        // 2 and 3, as the per-iteration window.
        assert_eq!(
            kept(&rows[..rows.len() - 1], 2, 2),
            vec![(2, 0), (2, 1), (3, 0), (3, 1)]
        );
        // The initial data counts as one whole iteration (at the position of its last
        // episode): in the window of three iterations' worth ending at (3, 0), out of
        // it one episode later.
        let initial = |k: &[(i32, i32)]| k.iter().filter(|p| p.0 == 0).count();
        assert_eq!(initial(&kept(&rows[..rows.len() - 2], 3, 2)), 15);
        assert_eq!(initial(&kept(&rows[..rows.len() - 1], 3, 2)), 0);
        assert_eq!(kept(&rows, 3, 2).first(), Some(&(1, 1)));
        assert!(episode_window(&[], 5, 5).is_empty());
    }
}
