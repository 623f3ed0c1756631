//! Optional bearer-token authentication, with a name and a scope per token.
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
//!
//! A line of the file is `DIGEST [NAME [SCOPE]]`. The name is who the
//! token's holder is: every job records the name that submitted it, and
//! Idempotency-Keys are scoped by it. The scope is what the holder may do
//! ([`Scope`]): `read`, `submit` (the default for a named token) or
//! `admin`. A bare digest, or what `sha256sum` prints (`DIGEST  -`), keeps
//! meaning admin, named after its digest's first eight hex digits, as a
//! plain token of CHAOSLAB_TOKEN is. The middleware refuses a `read` token
//! anything but GET with 403 before a handler runs, and hands the
//! [`Caller`] to the handlers, which check whose job a `submit` token
//! cancels or deletes. A file that others may write is refused (anyone on
//! the machine could grant themselves admin), one they may read warned
//! about.

use crate::error::ApiError;
use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use chaoslab_queue::digest::{hex, sha256};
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
    #[error(
        "token file {file}, line {line}: a name is 1 to 64 letters, digits or . _ @ - (got {name:?})"
    )]
    BadName {
        file: String,
        line: usize,
        name: String,
    },
    #[error("token file {file}, line {line}: the scope is read, submit or admin (got {scope:?})")]
    BadScope {
        file: String,
        line: usize,
        scope: String,
    },
    #[error("token file {file}, line {line}: nothing may follow the scope")]
    TrailingField { file: String, line: usize },
    #[error(
        "the token file {0} may be written by other users, who could grant themselves any scope: chmod o-w it"
    )]
    WorldWritable(String),
    #[error("the token file {0} holds no digests")]
    Empty(String),
    #[error("CHAOSLAB_TOKEN holds an empty token")]
    EmptyPlain,
}

/// What a token's holder may do, each scope including the one before.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    /// Every GET: jobs, results, plots, events, the fleet.
    Read,
    /// And submit jobs, and cancel or delete its own.
    Submit,
    /// And cancel or delete anyone's.
    Admin,
}

impl Scope {
    fn parse(text: &str) -> Option<Scope> {
        match text {
            "read" => Some(Scope::Read),
            "submit" => Some(Scope::Submit),
            "admin" => Some(Scope::Admin),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Scope::Read => "read",
            Scope::Submit => "submit",
            Scope::Admin => "admin",
        }
    }
}

/// Who made a request: the token's name and scope. Without tokens every
/// request is the local machine's, with every right and no name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub name: Option<Arc<str>>,
    pub scope: Scope,
}

impl Caller {
    /// A server without tokens: the machine's own users, trusted.
    pub fn local() -> Caller {
        Caller {
            name: None,
            scope: Scope::Admin,
        }
    }

    /// Refuses a caller below `scope`.
    pub fn require(&self, scope: Scope) -> Result<(), ApiError> {
        if self.scope >= scope {
            Ok(())
        } else {
            Err(ApiError::Forbidden {
                detail: format!(
                    "this token's scope is {}, and this needs {}",
                    self.scope.name(),
                    scope.name()
                ),
            })
        }
    }

    /// Refuses a caller that may not change a job `owner` submitted:
    /// admins change any, submitters their own.
    pub fn may_change(&self, owner: Option<&str>) -> Result<(), ApiError> {
        self.require(Scope::Submit)?;
        if self.scope == Scope::Admin || (self.name.is_some() && self.name.as_deref() == owner) {
            return Ok(());
        }
        Err(ApiError::Forbidden {
            detail: match owner {
                Some(owner) => {
                    format!("the job was submitted by {owner}; only they or an admin may change it")
                }
                None => "the job was submitted without a token; only an admin may change it".into(),
            },
        })
    }

    /// The Idempotency-Key as stored: a named caller's keys are its own.
    /// Names hold no `:`, so no two callers' stored keys meet.
    pub fn scoped_key(&self, key: String) -> String {
        match &self.name {
            Some(name) => format!("{name}:{key}"),
            None => key,
        }
    }
}

/// The caller of a request: the token's, or (no tokens configured, so the
/// middleware that sets it is not installed) the local machine's.
impl<S: Send + Sync> axum::extract::FromRequestParts<S> for Caller {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        _state: &S,
    ) -> Result<Caller, Self::Rejection> {
        Ok(parts
            .extensions
            .get::<Caller>()
            .cloned()
            .unwrap_or_else(Caller::local))
    }
}

/// `GET /v1/whoami`: the caller's name and scope, so that a page (the
/// dashboard) offers only what its token may do.
pub async fn whoami(caller: Caller) -> axum::Json<serde_json::Value> {
    axum::Json(serde_json::json!({
        "name": caller.name.as_deref(),
        "scope": caller.scope.name(),
    }))
}

/// One accepted token.
#[derive(Debug, Clone)]
struct Entry {
    digest: [u8; 32],
    caller: Caller,
}

/// The accepted tokens, as digests with their names and scopes.
#[derive(Clone)]
pub struct Tokens {
    entries: Arc<Vec<Entry>>,
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokens")
            .field("count", &self.entries.len())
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

fn valid_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '@' | '-'))
}

/// An unnamed token's name: `token-` and its digest's first eight hex
/// digits, which say nothing of the token itself.
fn digest_name(digest: &[u8; 32]) -> Arc<str> {
    Arc::from(format!("token-{}", &hex(digest)[..8]))
}

impl Tokens {
    /// Comma-separated plain tokens (CHAOSLAB_TOKEN), each admin.
    pub fn from_plain(list: &str) -> Result<Tokens, TokenError> {
        let entries = list
            .split(',')
            .map(str::trim)
            .map(|t| {
                if t.is_empty() {
                    return Err(TokenError::EmptyPlain);
                }
                let digest = sha256(t.as_bytes());
                Ok(Entry {
                    digest,
                    caller: Caller {
                        name: Some(digest_name(&digest)),
                        scope: Scope::Admin,
                    },
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Tokens {
            entries: Arc::new(entries),
        })
    }

    /// A file of `DIGEST [NAME [SCOPE]]` lines; blank lines and lines
    /// starting with `#` are skipped. Refused when others may write it.
    pub fn from_file(path: &Path) -> Result<Tokens, TokenError> {
        let name = path.display().to_string();
        check_permissions(path, &name)?;
        let text = std::fs::read_to_string(path).map_err(|e| TokenError::Read(name.clone(), e))?;
        let mut entries = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            entries.push(parse_line(line, &name, i + 1)?);
        }
        if entries.is_empty() {
            return Err(TokenError::Empty(name));
        }
        Ok(Tokens {
            entries: Arc::new(entries),
        })
    }

    pub fn union(self, other: Tokens) -> Tokens {
        let mut entries = (*self.entries).clone();
        entries.extend_from_slice(&other.entries);
        Tokens {
            entries: Arc::new(entries),
        }
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Whose `token` is, in time independent of which (or whether).
    pub fn caller(&self, token: &str) -> Option<Caller> {
        use subtle::ConditionallySelectable;
        let presented = sha256(token.as_bytes());
        let mut found = 0u64;
        let mut any = subtle::Choice::from(0);
        for (i, entry) in self.entries.iter().enumerate() {
            let matched = entry.digest.ct_eq(&presented);
            // The first match's index, chosen without a branch.
            found.conditional_assign(&(i as u64), matched & !any);
            any |= matched;
        }
        if bool::from(any) {
            let index = usize::try_from(found).ok()?;
            self.entries.get(index).map(|entry| entry.caller.clone())
        } else {
            None
        }
    }

    /// Whether `token` is one of ours.
    #[cfg(test)]
    fn accepts(&self, token: &str) -> bool {
        self.caller(token).is_some()
    }
}

/// One line of a token file.
fn parse_line(line: &str, file: &str, number: usize) -> Result<Entry, TokenError> {
    let mut fields = line.split_whitespace();
    let digest = fields
        .next()
        .and_then(parse_digest)
        .ok_or_else(|| TokenError::BadDigest {
            file: file.to_owned(),
            line: number,
        })?;
    let caller = match fields.next() {
        // A bare digest, or `sha256sum`'s `DIGEST  -`.
        None | Some("-") => Caller {
            name: Some(digest_name(&digest)),
            scope: Scope::Admin,
        },
        Some(name) => {
            if !valid_name(name) {
                return Err(TokenError::BadName {
                    file: file.to_owned(),
                    line: number,
                    name: name.chars().take(64).collect(),
                });
            }
            let scope = match fields.next() {
                None => Scope::Submit,
                Some(text) => Scope::parse(text).ok_or_else(|| TokenError::BadScope {
                    file: file.to_owned(),
                    line: number,
                    scope: text.chars().take(32).collect(),
                })?,
            };
            Caller {
                name: Some(Arc::from(name)),
                scope,
            }
        }
    };
    if fields.next().is_some() {
        return Err(TokenError::TrailingField {
            file: file.to_owned(),
            line: number,
        });
    }
    Ok(Entry { digest, caller })
}

/// Refuses a token file that others may write; warns when they may read it.
#[cfg(unix)]
fn check_permissions(path: &Path, name: &str) -> Result<(), TokenError> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path)
        .map_err(|e| TokenError::Read(name.to_owned(), e))?
        .permissions()
        .mode();
    if mode & 0o002 != 0 {
        return Err(TokenError::WorldWritable(name.to_owned()));
    }
    if mode & 0o004 != 0 {
        tracing::warn!(
            file = name,
            "the token file may be read by other users: its digests grant nothing, but its names say who may do what (chmod o-r)"
        );
    }
    Ok(())
}

#[cfg(not(unix))]
fn check_permissions(_path: &Path, _name: &str) -> Result<(), TokenError> {
    Ok(())
}

/// Rejects requests without a valid `Authorization: Bearer` token, and a
/// `read` token's requests that would change anything; hands the
/// [`Caller`] on to the handler.
pub async fn require_bearer(
    State(tokens): State<Tokens>,
    mut request: Request,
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
            Some((scheme, token)) if scheme.eq_ignore_ascii_case("bearer") => tokens
                .caller(token.trim())
                .ok_or("the bearer token is not valid"),
            _ => Err("only the Bearer scheme is accepted"),
        },
    };
    match verdict {
        Ok(caller) => {
            let reads = matches!(*request.method(), Method::GET | Method::HEAD);
            if !reads && let Err(refused) = caller.require(Scope::Submit) {
                return refused.into_response();
            }
            request.extensions_mut().insert(caller);
            next.run(request).await
        }
        Err(detail) => ApiError::Unauthorized { detail }.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &tempfile::TempDir, text: &str) -> std::path::PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let file = dir.path().join("tokens");
        std::fs::write(&file, text).expect("write");
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        file
    }

    #[test]
    fn plain_and_hashed_tokens_are_accepted_and_nothing_else() {
        let plain = Tokens::from_plain("alpha, beta").expect("tokens");
        assert!(plain.accepts("alpha") && plain.accepts("beta"));
        assert!(!plain.accepts("gamma") && !plain.accepts(""));
        let dir = tempfile::tempdir().expect("tempdir");
        let file = write(
            &dir,
            &format!(
                "# ops\n\n{}\n{}  -\n",
                hex(&sha256(b"gamma")),
                hex(&sha256(b"delta"))
            ),
        );
        let hashed = Tokens::from_file(&file).expect("tokens");
        assert!(hashed.accepts("gamma") && hashed.accepts("delta") && !hashed.accepts("alpha"));
        // Unnamed tokens are admins, named after their digests.
        let gamma = hashed.caller("gamma").expect("gamma");
        assert_eq!(gamma.scope, Scope::Admin);
        assert_eq!(
            gamma.name.as_deref(),
            Some(format!("token-{}", &hex(&sha256(b"gamma"))[..8]).as_str())
        );
        assert_eq!(plain.union(hashed).len(), 4);
    }

    #[test]
    fn lines_carry_a_name_and_a_scope() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = write(
            &dir,
            &format!(
                "{} dashboard read\n{} alice\n{}\tbob@lab submit\n{} ops admin\n",
                hex(&sha256(b"r")),
                hex(&sha256(b"a")),
                hex(&sha256(b"b")),
                hex(&sha256(b"o")),
            ),
        );
        let tokens = Tokens::from_file(&file).expect("tokens");
        let caller = |t: &str| tokens.caller(t).expect("known");
        assert_eq!(caller("r").scope, Scope::Read);
        assert_eq!(caller("a").scope, Scope::Submit, "a name alone submits");
        assert_eq!(caller("b").name.as_deref(), Some("bob@lab"));
        assert_eq!(caller("o").scope, Scope::Admin);
        // What each may do.
        assert!(caller("r").require(Scope::Submit).is_err());
        assert!(caller("a").may_change(Some("alice")).is_ok());
        assert!(caller("a").may_change(Some("bob@lab")).is_err());
        assert!(caller("a").may_change(None).is_err());
        assert!(caller("o").may_change(Some("alice")).is_ok());
        assert!(caller("r").may_change(Some("dashboard")).is_err());
        assert!(Caller::local().may_change(None).is_ok());
        assert_eq!(caller("a").scoped_key("k".into()), "alice:k");
        assert_eq!(Caller::local().scoped_key("k".into()), "k");
    }

    #[test]
    fn bad_token_files_are_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let digest = hex(&sha256(b"x"));
        for (text, expected) in [
            ("not-a-digest\n".to_owned(), "BadDigest"),
            (format!("{digest} al:ice\n"), "BadName"),
            (format!("{digest} alice owner\n"), "BadScope"),
            (format!("{digest} alice read extra\n"), "TrailingField"),
            ("# nothing\n".to_owned(), "Empty"),
        ] {
            let file = write(&dir, &text);
            let error = Tokens::from_file(&file).expect_err(&text);
            assert!(
                format!("{error:?}").starts_with(expected),
                "{text}: {error:?}"
            );
        }
        assert!(matches!(
            Tokens::from_plain("a,,b"),
            Err(TokenError::EmptyPlain)
        ));
    }

    #[test]
    fn a_token_file_others_may_write_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let file = write(&dir, &format!("{}\n", hex(&sha256(b"x"))));
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o666)).expect("chmod");
        assert!(matches!(
            Tokens::from_file(&file),
            Err(TokenError::WorldWritable(_))
        ));
        // Readable by others: accepted (with a warning).
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        assert!(Tokens::from_file(&file).is_ok());
    }
}
