//! Run secrets: tokens drawn from the operating system's secure random source (no fallback),
//! and comparisons whose time does not depend on where two secrets differ.

/// A secret string (a run token, an actor's credential). Its `Debug` and `Display` print
/// `***`, so no log line or error carries it by accident; [`Secret::expose`] is the one way
/// to the text, for the wire.
#[derive(Clone, Default, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(text: impl Into<String>) -> Self {
        Self(text.into())
    }

    /// The secret's text, to put on the wire or compare.
    pub fn expose(&self) -> &str {
        &self.0
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Whether `text` is this secret, compared in constant time ([`ct_eq`]).
    pub fn matches(&self, text: &str) -> bool {
        ct_eq(self.0.as_bytes(), text.as_bytes())
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

impl std::fmt::Display for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

/// Why no token could be drawn.
#[derive(Debug, thiserror::Error)]
#[error("the operating system's secure random source failed: {0}")]
pub struct RandomError(String);

/// Bytes of randomness in a token (64 hex digits).
pub const TOKEN_BYTES: usize = 32;

/// A fresh token: [`TOKEN_BYTES`] bytes from the OS's secure random source as lowercase hex.
/// There is no fallback: a token that could be guessed is worse than no run.
pub fn random_token() -> Result<String, RandomError> {
    let mut bytes = [0u8; TOKEN_BYTES];
    getrandom::fill(&mut bytes).map_err(|e| RandomError(e.to_string()))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Whether `a` and `b` are equal, in a time that depends on their lengths only (every byte is
/// compared, and the result is read once at the end).
pub fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y));
    std::hint::black_box(diff) == 0
}

/// Whether `s` reads as a token: at least 32 hex digits (runs before [`TOKEN_BYTES`] was 32
/// wrote 32), nothing else.
pub fn is_token(s: &str) -> bool {
    s.len() >= 32 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

/// Why a token file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    #[error("cannot read the token file {path}: {source}")]
    Read {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error(
        "the token file {path} is readable or writable by every user (mode {mode:o}): `chmod 600` it"
    )]
    Shared { path: std::path::PathBuf, mode: u32 },
    #[error(
        "{path} does not hold a token (at least 32 hex digits; `coordinator token --out FILE` writes one)"
    )]
    NotAToken { path: std::path::PathBuf },
}

/// The token in `file` ([`read_token_file`]), or the empty secret without one.
pub fn token_from(file: Option<&std::path::Path>) -> Result<Secret, TokenFileError> {
    Ok(Secret::new(match file {
        Some(path) => read_token_file(path)?,
        None => String::new(),
    }))
}

/// Why a token was refused where it was given.
#[derive(Debug, thiserror::Error)]
pub enum TokenSourceError {
    #[error(
        "--token is not taken: a token on the command line is visible to every user of the host \
         (ps, /proc). Write it to a file only you can read (`chmod 600`) and pass --token-file FILE"
    )]
    CommandLine,
    #[error(
        "{0} is set, and tokens are not read from the environment (a process's environment \
         reaches its children and its crash reports). Write the token to a file only you can \
         read and pass it with its --…-file flag, then unset {0}"
    )]
    Environment(&'static str),
}

/// Refuses a token given on the command line (`given`) or in one of the variables `vars`:
/// tokens come from files (or descriptors) only.
pub fn refuse_token_outside_files(
    given: bool,
    vars: &[&'static str],
) -> Result<(), TokenSourceError> {
    if given {
        return Err(TokenSourceError::CommandLine);
    }
    match vars.iter().find(|v| std::env::var_os(v).is_some()) {
        Some(v) => Err(TokenSourceError::Environment(v)),
        None => Ok(()),
    }
}

/// The token in a file someone else made (a mounted secret, `coordinator token`): the file must
/// not be readable by every user (group-readable is allowed, as a cluster's mounted secrets
/// can be) and must hold a token, surrounding whitespace aside.
pub fn read_token_file(path: &std::path::Path) -> Result<String, TokenFileError> {
    use std::os::unix::fs::PermissionsExt;
    let read = |source| TokenFileError::Read {
        path: path.to_owned(),
        source,
    };
    let mode = std::fs::metadata(path).map_err(read)?.permissions().mode() & 0o777;
    if mode & 0o007 != 0 {
        return Err(TokenFileError::Shared {
            path: path.to_owned(),
            mode,
        });
    }
    let text = std::fs::read_to_string(path).map_err(read)?;
    let token = text.trim();
    if !is_token(token) {
        return Err(TokenFileError::NotAToken {
            path: path.to_owned(),
        });
    }
    Ok(token.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_64_hex_digits_and_never_repeat() {
        let a = random_token().unwrap();
        let b = random_token().unwrap();
        assert_eq!(a.len(), 2 * TOKEN_BYTES);
        assert!(is_token(&a) && is_token(&b));
        assert_ne!(a, b);
    }

    #[test]
    fn equality_is_exact_and_length_aware() {
        assert!(ct_eq(b"abc", b"abc"));
        assert!(ct_eq(b"", b""));
        assert!(!ct_eq(b"abc", b"abd"));
        assert!(!ct_eq(b"abc", b"xbc"));
        assert!(!ct_eq(b"abc", b"abcd"));
        assert!(!ct_eq(b"abc", b""));
    }

    #[test]
    fn a_secret_never_prints_its_text() {
        let s = Secret::new("s3cret-text");
        assert_eq!(format!("{s:?}"), "***");
        assert_eq!(format!("{s}"), "***");
        #[derive(Debug)]
        #[allow(dead_code)]
        struct Holder {
            token: Secret,
        }
        let shown = format!("{:?}", Holder { token: s.clone() });
        assert!(!shown.contains("s3cret"), "{shown}");
        assert_eq!(s.expose(), "s3cret-text");
        assert!(s.matches("s3cret-text") && !s.matches("s3cret-tex"));
    }

    #[test]
    fn only_long_hex_strings_are_tokens() {
        assert!(is_token(&"a1".repeat(16)));
        assert!(!is_token(&"a1".repeat(15)), "31 digits: too short");
        assert!(!is_token(&format!("{}g", "a".repeat(40))));
        assert!(!is_token(&format!("{} ", "a".repeat(40))));
    }
}
