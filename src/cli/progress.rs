//! A one-line transfer progress report on stderr (carriage return, bytes, rate), shown only
//! when stderr is a terminal so that scripts and logs never see it. Thirty lines instead of a
//! progress-bar crate.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

/// Redraws at most this often.
const REDRAW_EVERY: Duration = Duration::from_millis(100);

pub struct Progress {
    what: &'static str,
    total_bytes: Option<u64>,
    done_bytes: u64,
    start: Instant,
    last_draw: Option<Instant>,
    shown: bool,
}

impl Progress {
    pub fn new(what: &'static str, total_bytes: Option<u64>) -> Progress {
        Progress {
            what,
            total_bytes,
            done_bytes: 0,
            start: Instant::now(),
            last_draw: None,
            shown: std::io::stderr().is_terminal(),
        }
    }

    pub fn add(&mut self, n: usize) {
        self.done_bytes += n as u64;
        if self.shown && self.last_draw.is_none_or(|t| t.elapsed() >= REDRAW_EVERY) {
            self.last_draw = Some(Instant::now());
            self.draw();
        }
    }

    fn draw(&self) {
        let secs = self.start.elapsed().as_secs_f64().max(1e-3);
        let rate = human_bytes((self.done_bytes as f64 / secs) as u64);
        let done = human_bytes(self.done_bytes);
        let line = match self.total_bytes {
            Some(t) if t > 0 => format!(
                "{} {done} / {} ({:.0}%), {rate}/s",
                self.what,
                human_bytes(t),
                100.0 * self.done_bytes as f64 / t as f64
            ),
            _ => format!("{} {done}, {rate}/s", self.what),
        };
        let mut err = std::io::stderr().lock();
        let _ = write!(err, "\r{line}\x1b[K");
        let _ = err.flush();
    }

    /// Draws the final figures and ends the line (if anything was drawn).
    pub fn finish(&self) {
        if self.shown && self.last_draw.is_some() {
            self.draw();
            eprintln!();
        }
    }
}

/// `1536` → `1.5 KiB`.
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = n as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{n} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn bytes_read_as_people_write_them() {
        assert_eq!(super::human_bytes(0), "0 B");
        assert_eq!(super::human_bytes(1023), "1023 B");
        assert_eq!(super::human_bytes(1536), "1.5 KiB");
        assert_eq!(super::human_bytes(5 << 30), "5.0 GiB");
    }
}
