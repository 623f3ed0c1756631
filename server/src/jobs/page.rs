//! Paging through the job list: the opaque token a page ends with.
//!
//! The list is ordered newest first by `(created_at, id)`, so a page's
//! position is the last row it held; the token is that pair, hex-encoded
//! so clients treat it as opaque. A token is parsed once, where the query
//! arrives ([`PageToken::from_str`]), and a forged or mangled one is
//! refused there rather than reaching the store.

use chaoslab_queue::digest::hex;
use std::str::FromStr;

/// Jobs per page unless asked otherwise, and at most.
pub const DEFAULT_PAGE_SIZE: u32 = 50;
pub const MAX_PAGE_SIZE: u32 = 1000;

/// Where a page ends: the last row's creation time (µs) and id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PageToken {
    pub created_at: i64,
    pub id: String,
}

/// A token this server did not issue.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("page_token is not one this server issued")]
pub struct ForeignToken;

impl PageToken {
    pub fn encode(&self) -> String {
        hex(format!("{}:{}", self.created_at, self.id).as_bytes())
    }
}

impl FromStr for PageToken {
    type Err = ForeignToken;

    fn from_str(token: &str) -> Result<Self, Self::Err> {
        if !token.len().is_multiple_of(2) || token.len() > 256 {
            return Err(ForeignToken);
        }
        let bytes: Option<Vec<u8>> = (0..token.len())
            .step_by(2)
            .map(|i| {
                token
                    .get(i..i + 2)
                    .and_then(|pair| u8::from_str_radix(pair, 16).ok())
            })
            .collect();
        let text = String::from_utf8(bytes.ok_or(ForeignToken)?).map_err(|_| ForeignToken)?;
        let (created_at, id) = text.split_once(':').ok_or(ForeignToken)?;
        let id = uuid::Uuid::parse_str(id)
            .map_err(|_| ForeignToken)?
            .hyphenated()
            .to_string();
        Ok(PageToken {
            created_at: created_at.parse().map_err(|_| ForeignToken)?,
            id,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_tokens_round_trip_and_reject_forgeries() {
        let token = PageToken {
            created_at: 1234,
            id: uuid::Uuid::now_v7().hyphenated().to_string(),
        };
        assert_eq!(token.encode().parse::<PageToken>(), Ok(token));
        for bad in [
            "",
            "zz",
            "abc",
            &hex(b"12:not-a-uuid"),
            &hex(b"x:0190c0c0-0000-7000-8000-000000000000"),
        ] {
            assert_eq!(bad.parse::<PageToken>(), Err(ForeignToken), "{bad}");
        }
    }
}
