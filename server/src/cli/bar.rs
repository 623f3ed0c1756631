//! The one-line progress bar on stderr that `chaoslab run` draws while a
//! job computes locally and `chaoslab submit --wait` / `watch` draw while
//! one computes on a server.
//!
//! It is redrawn in place with a carriage return, so callers create one
//! only when stderr is a terminal (a redirected log should not fill with
//! redraws) and end the line with [`Bar::finish`]. Reports may arrive out
//! of order from several threads (rayon workers, a reconnected event
//! stream replaying what it missed), so a report behind the last one drawn
//! is dropped, unless the total changed (a job that restarted).

use chaoslab_worker::control::Progress;
use std::io::Write;
use std::sync::Mutex;
use std::time::Instant;

/// Characters between the brackets.
const WIDTH: usize = 30;

/// A progress bar on stderr.
#[derive(Debug)]
pub struct Bar {
    started: Instant,
    /// The last (done, total) drawn.
    last: Mutex<Option<(u64, u64)>>,
}

impl Default for Bar {
    fn default() -> Self {
        Bar::new()
    }
}

impl Bar {
    pub fn new() -> Bar {
        Bar {
            started: Instant::now(),
            last: Mutex::new(None),
        }
    }

    /// Redraws the bar at `done` of `total`.
    pub fn draw(&self, done: u64, total: u64) {
        let Ok(mut last) = self.last.lock() else {
            return;
        };
        if last.is_some_and(|(d, t)| t == total && done < d) {
            return;
        }
        *last = Some((done, total));
        let _ = std::io::stderr()
            .lock()
            .write_all(line(done, total, self.started.elapsed().as_secs_f64()).as_bytes());
    }

    /// Ends the bar's line, if anything was drawn.
    pub fn finish(&self) {
        if self.last.lock().is_ok_and(|last| last.is_some()) {
            let _ = writeln!(std::io::stderr());
        }
    }
}

/// `\r[#####.....]  50.0% (5/10)    1.2 s`
fn line(done: u64, total: u64, seconds: f64) -> String {
    let fraction = if total == 0 {
        1.0
    } else {
        (done as f64 / total as f64).clamp(0.0, 1.0)
    };
    let filled = ((fraction * WIDTH as f64).round() as usize).min(WIDTH);
    format!(
        "\r[{}{}] {:5.1}% ({done}/{total}) {seconds:6.1} s",
        "#".repeat(filled),
        ".".repeat(WIDTH - filled),
        100.0 * fraction,
    )
}

impl Progress for Bar {
    fn report(&self, done: u64, total: u64) {
        self.draw(done, total);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_shows_the_fraction_and_never_overflows() {
        assert_eq!(
            line(5, 10, 1.25),
            "\r[###############...............]  50.0% (5/10)    1.2 s"
        );
        assert!(line(0, 0, 0.0).contains("100.0%"));
        assert!(line(12, 10, 0.0).contains(&format!("[{}]", "#".repeat(WIDTH))));
    }
}
