//! Optional bearer-token authentication.
//!
//! Tokens are kept only as SHA-256 digests: a token file holds one hex
//! digest per line (so the file itself grants nothing when read), and plain
//! tokens from CHAOSLAB_TOKEN are hashed on load. A presented token is
//! hashed and compared with every stored digest in constant time (`subtle`),
//! and the loop does not stop at a match, so neither the comparison nor
//! the number of configured tokens leaks through timing. When no tokens are
//! configured the middleware is not installed at all (and the server binds
//! to loopback unless told otherwise, see `config`). Which routes need a
//! token is the router's business, not this module's: `api::app` puts the
//! middleware on the protected routes only (`route_layer`), so the public
//! ones (liveness, the dashboard's page and assets) are never seen here.

use crate::error::ApiError;
use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use chaoslab_queue::digest::sha256;
use std::path::Path;
use std::sync::Arc;
use subtle::ConstantTimeEq;

/// Why tokens could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    #[error("cannot read the token file {0}: {1}")]
    Read(String, std::io::Error),
    #[error("token file {file}, line {line}: expected a SHA-256 digest as 64 hex digits")]
    BadDigest { file: String, line: usize },
    #[error("the token file {0} holds no digests")]
    Empty(String),
    #[error("CHAOSLAB_TOKEN holds an empty token")]
    EmptyPlain,
}

/// The accepted tokens, as digests.
#[derive(Clone)]
pub struct Tokens {
    digests: Arc<Vec<[u8; 32]>>,
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokens")
            .field("count", &self.digests.len())
            .finish()
    }
}

fn parse_digest(text: &str) -> Option<[u8; 32]> {
    let text = text.as_bytes();
    if text.len() != 64 {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, pair) in text.chunks(2).enumerate() {
        let s = std::str::from_utf8(pair).ok()?;
        out[i] = u8::from_str_radix(s, 16).ok()?;
    }
    Some(out)
}

impl Tokens {
    /// Comma-separated plain tokens (CHAOSLAB_TOKEN).
    pub fn from_plain(list: &str) -> Result<Tokens, TokenError> {
        let digests = list
            .split(',')
            .map(str::trim)
            .map(|t| {
                if t.is_empty() {
                    Err(TokenError::EmptyPlain)
                } else {
                    Ok(sha256(t.as_bytes()))
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Tokens {
            digests: Arc::new(digests),
        })
    }

    /// A file of hex SHA-256 digests, one per line; blank lines and lines
    /// starting with `#` are skipped. A line may be what `sha256sum`
    /// prints (`HEX  -` or `HEX  file`): only its first field counts.
    pub fn from_file(path: &Path) -> Result<Tokens, TokenError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| TokenError::Read(name.clone(), e))?;
        let mut digests = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let digest = line.split_whitespace().next().unwrap_or(line);
            digests.push(parse_digest(digest).ok_or(TokenError::BadDigest {
                file: name.clone(),
                line: i + 1,
            })?);
        }
        if digests.is_empty() {
            return Err(TokenError::Empty(name));
        }
        Ok(Tokens {
            digests: Arc::new(digests),
        })
    }

    pub fn union(self, other: Tokens) -> Tokens {
        let mut digests = (*self.digests).clone();
        digests.extend_from_slice(&other.digests);
        Tokens {
            digests: Arc::new(digests),
        }
    }

    pub fn len(&self) -> usize {
        self.digests.len()
    }

    pub fn is_empty(&self) -> bool {
        self.digests.is_empty()
    }

    /// Whether `token` is one of ours, in time independent of which.
    pub fn accepts(&self, token: &str) -> bool {
        let presented = sha256(token.as_bytes());
        let mut matched = subtle::Choice::from(0);
        for digest in self.digests.iter() {
            matched |= digest.ct_eq(&presented);
        }
        matched.into()
    }
}

/// Rejects requests without a valid `Authorization: Bearer` token.
pub async fn require_bearer(
    State(tokens): State<Tokens>,
    request: Request,
    next: Next,
) -> Response {
    let presented = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(str::trim);
    let verdict = match presented {
        None => Err("send `Authorization: Bearer <token>`"),
        Some(value) => match value.split_once(' ') {
            Some((scheme, token)) if scheme.eq_ignore_ascii_case("bearer") => {
                if tokens.accepts(token.trim()) {
                    Ok(())
                } else {
                    Err("the bearer token is not valid")
                }
            }
            _ => Err("only the Bearer scheme is accepted"),
        },
    };
    match verdict {
        Ok(()) => next.run(request).await,
        Err(detail) => ApiError::Unauthorized { detail }.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use chaoslab_queue::digest::hex;

    #[test]
    fn plain_and_hashed_tokens_are_accepted_and_nothing_else() {
        let plain = Tokens::from_plain("alpha, beta").expect("tokens");
        assert!(plain.accepts("alpha") && plain.accepts("beta"));
        assert!(!plain.accepts("gamma") && !plain.accepts(""));
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("tokens");
        std::fs::write(
            &file,
            format!(
                "# ops\n\n{}\n{}  -\n",
                hex(&sha256(b"gamma")),
                hex(&sha256(b"delta"))
            ),
        )
        .expect("write");
        let hashed = Tokens::from_file(&file).expect("tokens");
        assert!(hashed.accepts("gamma") && hashed.accepts("delta") && !hashed.accepts("alpha"));
        assert_eq!(plain.union(hashed).len(), 4);
    }

    #[test]
    fn bad_token_files_are_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("tokens");
        std::fs::write(&file, "not-a-digest\n").expect("write");
        assert!(matches!(
            Tokens::from_file(&file),
            Err(TokenError::BadDigest { line: 1, .. })
        ));
        std::fs::write(&file, "# nothing\n").expect("write");
        assert!(matches!(
            Tokens::from_file(&file),
            Err(TokenError::Empty(_))
        ));
        assert!(matches!(
            Tokens::from_plain("a,,b"),
            Err(TokenError::EmptyPlain)
        ));
    }
}
