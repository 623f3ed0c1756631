//! Job ids: a UUID (version 7 for the jobs this server makes), parsed once
//! where it enters and carried as [`JobId`] from there on.
//!
//! The canonical form is the lower-case hyphenated one the store keeps, so
//! a client may send any spelling `uuid` accepts (upper case, braces) and
//! still name the same row; a string that is no UUID never reaches the
//! store and is refused with the parameter named (`api::extract` turns
//! [`InvalidJobId`] into a field-level 400).

use std::fmt;
use std::str::FromStr;

/// A job id in its canonical form.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct JobId(String);

/// Text that is not a job id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{given}` is not a job id: expected a UUID such as 0190c0c0-0000-7000-8000-000000000000")]
pub struct InvalidJobId {
    /// The text given, cut to 64 characters for the message.
    pub given: String,
}

impl JobId {
    /// A new id, ordered by creation time (UUID version 7).
    pub fn generate() -> JobId {
        JobId(uuid::Uuid::now_v7().hyphenated().to_string())
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    pub fn into_string(self) -> String {
        self.0
    }
}

impl FromStr for JobId {
    type Err = InvalidJobId;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        uuid::Uuid::parse_str(text)
            .map(|u| JobId(u.hyphenated().to_string()))
            .map_err(|_| InvalidJobId {
                given: text.chars().take(64).collect(),
            })
    }
}

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl AsRef<str> for JobId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_canonical_and_non_ids_refused() {
        let id: JobId = "0190C0C0-0000-7000-8000-00000000000A"
            .parse()
            .expect("a UUID");
        assert_eq!(id.as_str(), "0190c0c0-0000-7000-8000-00000000000a");
        let fresh = JobId::generate();
        assert_eq!(fresh.as_str().parse::<JobId>(), Ok(fresh.clone()));
        for bad in ["", "not-a-job-id", "../healthz", "0190c0c0-0000-7000-8000"] {
            let e = bad.parse::<JobId>().expect_err(bad);
            assert_eq!(e.given, bad);
        }
        let long = "x".repeat(500);
        assert_eq!(long.parse::<JobId>().expect_err("long").given.len(), 64);
    }
}
