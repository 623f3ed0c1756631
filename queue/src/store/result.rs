//! How a result is kept: its JSON bytes, gzip-compressed above 64 KiB.
//!
//! Results are written once and read many times; most are small (an
//! analysis, a sweep's grid), but a simulate job's series can run to tens
//! of megabytes of JSON, which compresses several-fold. The encoding is
//! recorded per row so that either kind can be read back, and the SHA-256
//! of the uncompressed bytes is kept as the result's ETag, so a conditional
//! GET never has to touch the blob.

use flate2::Compression;
use flate2::read::GzDecoder;
use flate2::write::GzEncoder;
use std::io::{Read, Write};

/// Results larger than this are compressed.
pub const COMPRESS_ABOVE: usize = 64 * 1024;

/// How the bytes of a stored result are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Identity,
    Gzip,
}

impl Encoding {
    /// The name stored in the `encoding` column.
    pub fn name(self) -> &'static str {
        match self {
            Encoding::Identity => "identity",
            Encoding::Gzip => "gzip",
        }
    }

    pub fn from_name(name: &str) -> Option<Encoding> {
        [Encoding::Identity, Encoding::Gzip]
            .into_iter()
            .find(|e| e.name() == name)
    }
}

/// A result as it is stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredResult {
    pub encoding: Encoding,
    /// Uncompressed size in bytes.
    pub size: i64,
    /// SHA-256 of the uncompressed JSON, hex.
    pub sha256: String,
    pub data: Vec<u8>,
}

/// Read by hand, as the store's other rows are (`store::JobRow`).
impl<'r, R: sqlx::Row> sqlx::FromRow<'r, R> for StoredResult
where
    &'r str: sqlx::ColumnIndex<R>,
    Encoding: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    i64: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    String: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    Vec<u8>: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
{
    fn from_row(row: &'r R) -> Result<Self, sqlx::Error> {
        Ok(StoredResult {
            encoding: row.try_get("encoding")?,
            size: row.try_get("size")?,
            sha256: row.try_get("sha256")?,
            data: row.try_get("data")?,
        })
    }
}

impl StoredResult {
    /// Encodes a result's JSON for storage.
    pub fn encode(json: Vec<u8>) -> std::io::Result<StoredResult> {
        let size = i64::try_from(json.len()).unwrap_or(i64::MAX);
        let sha256 = crate::digest::hex(&crate::digest::sha256(&json));
        if json.len() <= COMPRESS_ABOVE {
            return Ok(StoredResult {
                encoding: Encoding::Identity,
                size,
                sha256,
                data: json,
            });
        }
        let mut encoder = GzEncoder::new(Vec::with_capacity(json.len() / 4), Compression::fast());
        encoder.write_all(&json)?;
        Ok(StoredResult {
            encoding: Encoding::Gzip,
            size,
            sha256,
            data: encoder.finish()?,
        })
    }

    /// The uncompressed JSON as a reader, decompressed as it is read (so a
    /// large result is never held decoded whole).
    pub fn into_reader(self) -> Box<dyn Read + Send> {
        match self.encoding {
            Encoding::Identity => Box::new(std::io::Cursor::new(self.data)),
            Encoding::Gzip => Box::new(GzDecoder::new(std::io::Cursor::new(self.data))),
        }
    }

    /// The uncompressed JSON.
    pub fn decode(self) -> std::io::Result<Vec<u8>> {
        match self.encoding {
            Encoding::Identity => Ok(self.data),
            Encoding::Gzip => {
                let mut out = Vec::with_capacity(usize::try_from(self.size).unwrap_or(0));
                GzDecoder::new(self.data.as_slice()).read_to_end(&mut out)?;
                Ok(out)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_results_stay_plain_and_large_ones_round_trip_compressed() {
        let small = br#"{"L":0.5}"#.to_vec();
        let stored = StoredResult::encode(small.clone()).expect("encodes");
        assert_eq!(stored.encoding, Encoding::Identity);
        assert_eq!(stored.decode().expect("decodes"), small);

        let large: Vec<u8> = format!("[{}0]", "0.123456789,".repeat(20_000)).into_bytes();
        let stored = StoredResult::encode(large.clone()).expect("encodes");
        assert_eq!(stored.encoding, Encoding::Gzip);
        assert!(
            stored.data.len() < large.len() / 4,
            "{} bytes",
            stored.data.len()
        );
        assert_eq!(stored.size as usize, large.len());
        assert_eq!(
            stored.sha256,
            crate::digest::hex(&crate::digest::sha256(&large))
        );
        let mut streamed = Vec::new();
        stored
            .clone()
            .into_reader()
            .read_to_end(&mut streamed)
            .expect("reads");
        assert_eq!(streamed, large);
        assert_eq!(stored.decode().expect("decodes"), large);
    }
}
