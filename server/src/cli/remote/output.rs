//! Where a downloaded answer goes: a file, through `FILE.part` renamed
//! once complete, so an answer cut off and fetched again never leaves
//! half a file; or stdout as it arrives, so memory holds a frame and not
//! the answer, and one cut off after its first bytes is not fetched again
//! there. [`Restart`] is what the download needs of either.

use super::RemoteError;
use super::http::{Call, Remote};
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

/// Downloads `call` into the file `output` (through `FILE.part`, renamed
/// once complete, so an answer cut off and fetched again never leaves half
/// a file) or onto stdout as it arrives (memory holds a frame, not the
/// answer; one cut off after its first bytes is not fetched again there).
pub(super) async fn write_output(
    remote: &Remote,
    call: &Call,
    output: Option<&Path>,
) -> Result<(), RemoteError> {
    match output {
        Some(path) => {
            let mut part = path.as_os_str().to_owned();
            part.push(".part");
            let part = PathBuf::from(part);
            let mut file = std::fs::File::create(&part).map_err(RemoteError::Write)?;
            let fetched = remote.download(call, &mut file).await;
            drop(file);
            match fetched {
                Ok(()) => std::fs::rename(&part, path).map_err(RemoteError::Write),
                Err(e) => {
                    let _ = std::fs::remove_file(&part);
                    Err(e)
                }
            }
        }
        None => {
            let mut out = StdoutSink {
                out: std::io::stdout(),
                written: false,
            };
            match remote.download(call, &mut out).await {
                // A reader that has gone (`| head`) wanted no more.
                Err(RemoteError::Write(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
                done => done,
            }
        }
    }
}

/// Something a download can be written to and started over in.
pub trait Restart: Write {
    /// Forgets what was written, or says why it cannot.
    fn restart(&mut self) -> std::io::Result<()>;
}

impl Restart for std::fs::File {
    fn restart(&mut self) -> std::io::Result<()> {
        self.set_len(0)?;
        self.rewind()
    }
}

/// Standard output as a download's sink: started over only while nothing
/// has reached it.
struct StdoutSink {
    out: std::io::Stdout,
    written: bool,
}

impl Write for StdoutSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.out.write(buf)?;
        self.written |= n > 0;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

impl Restart for StdoutSink {
    fn restart(&mut self) -> std::io::Result<()> {
        if self.written {
            return Err(std::io::Error::other(
                "part of the answer is on standard output already (--output FILE fetches a broken answer again)",
            ));
        }
        Ok(())
    }
}
