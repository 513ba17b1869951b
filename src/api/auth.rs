//! Bearer-token check for the SkuRegistry and Segmenter services (health and reflection stay open for
//! probes). The token is compared in constant time.

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

#[derive(Clone)]
pub struct BearerAuth {
    expected: Option<std::sync::Arc<Vec<u8>>>,
}

impl BearerAuth {
    pub fn new(token: Option<String>) -> Self {
        Self {
            expected: token
                .map(|t| std::sync::Arc::new(format!("Bearer {}", t.trim()).into_bytes())),
        }
    }

    pub fn check<T>(&self, req: Request<T>) -> Result<Request<T>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(req);
        };
        let given = req
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes())
            .unwrap_or_default();
        if given.len() == expected.len() && bool::from(given.ct_eq(expected)) {
            Ok(req)
        } else if given.is_empty() {
            Err(Status::unauthenticated(
                "missing authorization metadata; send `authorization: Bearer <token>`",
            ))
        } else {
            Err(Status::unauthenticated("the bearer token is not valid"))
        }
    }
}

/// Reads the token file: its first line, trimmed; an empty file is an error (auth silently off would be worse).
pub fn read_token_file(path: &std::path::Path) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("reading the auth token file {}: {e}", path.display()))?;
    let token = text.lines().next().unwrap_or("").trim().to_string();
    anyhow::ensure!(
        !token.is_empty(),
        "the auth token file {} is empty",
        path.display()
    );
    Ok(token)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_tokens() {
        let auth = BearerAuth::new(Some("s3cret".into()));
        let mut ok = Request::new(());
        ok.metadata_mut()
            .insert("authorization", "Bearer s3cret".parse().unwrap());
        assert!(auth.check(ok).is_ok());
        let mut bad = Request::new(());
        bad.metadata_mut()
            .insert("authorization", "Bearer s3cres".parse().unwrap());
        assert_eq!(
            auth.check(bad).unwrap_err().code(),
            tonic::Code::Unauthenticated
        );
        assert_eq!(
            auth.check(Request::new(())).unwrap_err().code(),
            tonic::Code::Unauthenticated
        );
        assert!(BearerAuth::new(None).check(Request::new(())).is_ok());
    }
}
