//! Optional bearer-token access control. With tokens configured (`--auth-tokens-file`, one
//! token per line, or `A2R_AUTH_TOKENS`, comma-separated), every reward RPC must carry
//! `authorization: Bearer <token>` for one of them, compared in constant time; anything else
//! gets UNAUTHENTICATED. Health and reflection stay open for probes unless
//! `--auth-protect-health`. Without tokens the server is open, as before.
use std::path::Path;
use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

/// The accepted tokens (empty: no access control).
#[derive(Clone, Default)]
pub struct Tokens(Arc<Vec<Vec<u8>>>);

/// Why the tokens could not be read.
#[derive(Debug, thiserror::Error)]
#[error("auth tokens {source_name}: {message}")]
pub struct TokensError {
    source_name: String,
    message: String,
}

impl Tokens {
    /// The tokens of `file` (one per line; blank lines and `#` comments skipped) and of `list`
    /// (comma-separated). A named file that cannot be read, or that holds no token, is an
    /// error: a server meant to be protected never starts open by mistake.
    pub fn load(file: Option<&Path>, list: Option<&str>) -> Result<Self, TokensError> {
        let mut tokens = Vec::new();
        if let Some(path) = file {
            let err = |message: String| TokensError {
                source_name: path.display().to_string(),
                message,
            };
            let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
            tokens.extend(
                text.lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty() && !l.starts_with('#'))
                    .map(|l| l.as_bytes().to_vec()),
            );
            if tokens.is_empty() {
                return Err(err("holds no token".into()));
            }
        }
        if let Some(list) = list {
            tokens.extend(
                list.split(',')
                    .map(str::trim)
                    .filter(|t| !t.is_empty())
                    .map(|t| t.as_bytes().to_vec()),
            );
        }
        Ok(Self(Arc::new(tokens)))
    }

    /// Whether access control is on.
    pub fn enabled(&self) -> bool {
        !self.0.is_empty()
    }

    /// Whether `presented` is one of the tokens (constant time in the token bytes).
    fn accepts(&self, presented: &[u8]) -> bool {
        let mut ok = subtle::Choice::from(0u8);
        for t in self.0.iter() {
            // Lengths are compared first (a length is not a secret worth hiding here).
            if t.len() == presented.len() {
                ok |= t.as_slice().ct_eq(presented);
            }
        }
        ok.into()
    }

    /// The interceptor check: passes a request with an accepted bearer token (or any request
    /// when access control is off).
    pub fn check(&self, req: Request<()>) -> Result<Request<()>, Status> {
        if !self.enabled() {
            return Ok(req);
        }
        let presented = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim);
        match presented {
            Some(t) if self.accepts(t.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("the bearer token is not accepted")),
            None => Err(Status::unauthenticated(
                "this server requires `authorization: Bearer <token>` metadata",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(header: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(h) = header {
            r.metadata_mut()
                .insert("authorization", h.parse().expect("header"));
        }
        r
    }

    #[test]
    fn only_listed_tokens_pass() {
        let dir = tempfile::tempdir().expect("tmp");
        let file = dir.path().join("tokens");
        std::fs::write(&file, "# readers\nalpha-123\n\n  beta-456  \n").expect("write");
        let t = Tokens::load(Some(&file), Some("gamma")).expect("tokens");
        assert!(t.enabled());
        for ok in ["Bearer alpha-123", "Bearer beta-456", "Bearer gamma"] {
            assert!(t.check(with(Some(ok))).is_ok(), "{ok}");
        }
        for bad in [
            None,
            Some("Bearer alpha-12"),
            Some("alpha-123"),
            Some("Bearer "),
        ] {
            let e = t.check(with(bad)).expect_err("refused");
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
        let open = Tokens::load(None, None).expect("none");
        assert!(!open.enabled());
        assert!(open.check(with(None)).is_ok());
    }

    #[test]
    fn a_tokens_file_that_cannot_protect_is_an_error() {
        let dir = tempfile::tempdir().expect("tmp");
        let missing = dir.path().join("missing");
        let e = Tokens::load(Some(&missing), None)
            .err()
            .expect("missing file");
        assert!(e.to_string().contains("missing"), "{e}");
        let empty = dir.path().join("empty");
        std::fs::write(&empty, "# nothing\n\n").expect("write");
        let e = Tokens::load(Some(&empty), None).err().expect("no token");
        assert!(e.to_string().contains("holds no token"), "{e}");
    }
}
