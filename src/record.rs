//! LCM event logs (the format of `lcm-logger`, `lcm-logplayer` and `lcm-spy`): a writer
//! used by `mbmpc run --record` for `DIR/traffic.lcmlog`, and a reader for tests and
//! tools. Each event is, big-endian: sync word `0xEDA1DA01` (u32), event number (i64,
//! from 0 in steps of 1), timestamp (i64, µs since the Unix epoch, when it was
//! received), channel length (i32), data length (i32), the channel (UTF-8, no NUL) and
//! the message bytes as they were on the bus.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// The sync word that starts every event.
pub const SYNC: u32 = 0xEDA1_DA01;

/// Why a log could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: event {index} at byte {offset}: {why}")]
    Format {
        path: PathBuf,
        index: usize,
        offset: u64,
        why: String,
    },
}

/// One event of a log.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    pub number: i64,
    /// µs since the Unix epoch.
    pub utime: i64,
    pub channel: String,
    pub data: Vec<u8>,
}

/// Writes events to an LCM log file.
pub struct EventLogWriter {
    path: PathBuf,
    file: BufWriter<File>,
    next: i64,
    /// The last time stamp written: event times never go backwards in the log.
    last_utime: i64,
}

impl EventLogWriter {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<EventLogWriter, RecordError> {
        let file = File::create(path).map_err(|source| RecordError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(EventLogWriter {
            path: path.to_path_buf(),
            file: BufWriter::new(file),
            next: 0,
            last_utime: i64::MIN,
        })
    }

    /// Events written so far.
    pub fn events(&self) -> i64 {
        self.next
    }

    /// Appends one event (buffered; see `flush`). Receive times taken by different
    /// threads of liblcm can be a few µs out of order; the log keeps them non-decreasing,
    /// as players expect.
    pub fn write(&mut self, utime: i64, channel: &str, data: &[u8]) -> Result<(), RecordError> {
        let utime = utime.max(self.last_utime);
        self.last_utime = utime;
        let mut head = Vec::with_capacity(28 + channel.len());
        head.extend_from_slice(&SYNC.to_be_bytes());
        head.extend_from_slice(&self.next.to_be_bytes());
        head.extend_from_slice(&utime.to_be_bytes());
        head.extend_from_slice(&(channel.len() as i32).to_be_bytes());
        head.extend_from_slice(&(data.len() as i32).to_be_bytes());
        head.extend_from_slice(channel.as_bytes());
        let io = |source| RecordError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.write_all(&head).map_err(io)?;
        self.file.write_all(data).map_err(io)?;
        self.next += 1;
        Ok(())
    }

    /// Flushes the buffer to the file.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.file.flush().map_err(|source| RecordError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

impl Drop for EventLogWriter {
    fn drop(&mut self) {
        let _ = self.file.flush();
    }
}

/// Reads every event of a log. A log cut short by a crash ends at its last whole event
/// (returned with `truncated = true`); a wrong sync word is an error.
pub fn read_log(path: &Path) -> Result<(Vec<Event>, bool), RecordError> {
    let file = File::open(path).map_err(|source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut r = BufReader::new(file);
    let mut events = Vec::new();
    let mut offset = 0u64;
    loop {
        let mut head = [0u8; 28];
        match read_full(&mut r, &mut head) {
            Ok(0) => return Ok((events, false)),
            Ok(n) if n < head.len() => return Ok((events, true)),
            Ok(_) => {}
            Err(source) => {
                return Err(RecordError::Io {
                    path: path.to_path_buf(),
                    source,
                })
            }
        }
        let bad = |why: String| RecordError::Format {
            path: path.to_path_buf(),
            index: events.len(),
            offset,
            why,
        };
        let be32 = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        let be64 = |b: &[u8]| {
            let mut a = [0u8; 8];
            a.copy_from_slice(b);
            i64::from_be_bytes(a)
        };
        if be32(&head[0..4]) != SYNC {
            return Err(bad(format!("sync word {:#010x}", be32(&head[0..4]))));
        }
        let number = be64(&head[4..12]);
        let utime = be64(&head[12..20]);
        let clen = be32(&head[20..24]) as i32;
        let dlen = be32(&head[24..28]) as i32;
        if !(0..=1024).contains(&clen) || dlen < 0 {
            return Err(bad(format!("channel length {clen}, data length {dlen}")));
        }
        let mut body = vec![0u8; clen as usize + dlen as usize];
        let n = read_full(&mut r, &mut body).map_err(|source| RecordError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        if n < body.len() {
            return Ok((events, true));
        }
        let data = body.split_off(clen as usize);
        let channel = String::from_utf8(body).map_err(|e| bad(format!("channel: {e}")))?;
        offset += 28 + clen as u64 + dlen as u64;
        events.push(Event {
            number,
            utime,
            channel,
            data,
        });
    }
}

/// Reads until `buf` is full or the end of the file; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.lcmlog");
        {
            let mut w = EventLogWriter::create(&path).unwrap();
            w.write(5, "A", &[1, 2, 3]).unwrap();
            w.write(7, "BB", &[]).unwrap();
        }
        let (ev, cut) = read_log(&path).unwrap();
        assert!(!cut);
        assert_eq!(ev.len(), 2);
        assert_eq!(
            ev[0],
            Event {
                number: 0,
                utime: 5,
                channel: "A".into(),
                data: vec![1, 2, 3]
            }
        );
        assert_eq!(ev[1].number, 1);
        assert_eq!(ev[1].channel, "BB");
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[0..4], &[0xED, 0xA1, 0xDA, 0x01]);
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        let (ev, cut) = read_log(&path).unwrap();
        assert!(cut);
        assert_eq!(ev.len(), 1);
    }
}
