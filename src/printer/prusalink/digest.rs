//! HTTP Digest access authentication (RFC 7616), the scheme PrusaLink asks for when it is set to a
//! user and password instead of an API key: the client's answer to a challenge, and the check the
//! mock printer makes of it. MD5 and SHA-256, each also in its `-sess` form; `qop=auth` or none.
//!
//! By hand because no well-kept crate for it is in the registry the project may use; the
//! algorithm is the RFC's and small.

use md5::Digest as _;
use sha2::Digest as _;
use std::collections::HashMap;

/// The hash a challenge names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Algorithm {
    /// `MD5` (the default when the challenge names none).
    Md5,
    /// `MD5-sess`.
    Md5Sess,
    /// `SHA-256`.
    Sha256,
    /// `SHA-256-sess`.
    Sha256Sess,
}

impl Algorithm {
    fn parse(s: &str) -> Option<Algorithm> {
        match s.to_ascii_uppercase().as_str() {
            "MD5" => Some(Algorithm::Md5),
            "MD5-SESS" => Some(Algorithm::Md5Sess),
            "SHA-256" => Some(Algorithm::Sha256),
            "SHA-256-SESS" => Some(Algorithm::Sha256Sess),
            _ => None,
        }
    }

    /// The name as written in the header.
    pub fn as_str(self) -> &'static str {
        match self {
            Algorithm::Md5 => "MD5",
            Algorithm::Md5Sess => "MD5-sess",
            Algorithm::Sha256 => "SHA-256",
            Algorithm::Sha256Sess => "SHA-256-sess",
        }
    }

    fn hash(self, data: &str) -> String {
        match self {
            Algorithm::Md5 | Algorithm::Md5Sess => hex(&md5::Md5::digest(data.as_bytes())),
            Algorithm::Sha256 | Algorithm::Sha256Sess => hex(&sha2::Sha256::digest(data.as_bytes())),
        }
    }

    fn sess(self) -> bool {
        matches!(self, Algorithm::Md5Sess | Algorithm::Sha256Sess)
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Why a `WWW-Authenticate` or `Authorization` header cannot be used.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DigestError {
    /// Not the Digest scheme.
    #[error("not a Digest header: {0:?}")]
    NotDigest(String),
    /// A parameter the scheme needs is missing.
    #[error("Digest header without `{0}`")]
    Missing(&'static str),
    /// An algorithm this client does not speak.
    #[error("Digest algorithm {0:?} is not supported (MD5, MD5-sess, SHA-256, SHA-256-sess are)")]
    Algorithm(String),
    /// A quality of protection other than `auth`.
    #[error("Digest qop {0:?} is not supported (only auth is)")]
    Qop(String),
}

/// A server's `WWW-Authenticate: Digest …` challenge.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Challenge {
    /// The protection space (the user's password is for this realm).
    pub realm: String,
    /// The server's nonce.
    pub nonce: String,
    /// Given back unchanged.
    pub opaque: Option<String>,
    /// The hash.
    pub algorithm: Algorithm,
    /// `qop=auth` offered (else the RFC 2069 form without a client nonce).
    pub qop_auth: bool,
    /// The previous nonce expired: the credentials were right.
    pub stale: bool,
}

/// `key=value, key="quoted"` pairs after the scheme name (keys lower-cased).
fn params(s: &str) -> HashMap<String, String> {
    let mut out = HashMap::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        let Some(eq) = rest.find('=') else { break };
        let key = rest[..eq].trim().trim_start_matches(',').trim().to_ascii_lowercase();
        rest = rest[eq + 1..].trim_start();
        let value;
        if let Some(q) = rest.strip_prefix('"') {
            let mut v = String::new();
            let mut chars = q.char_indices();
            let mut end = q.len();
            while let Some((i, c)) = chars.next() {
                match c {
                    '\\' => {
                        if let Some((_, n)) = chars.next() {
                            v.push(n);
                        }
                    }
                    '"' => {
                        end = i + 1;
                        break;
                    }
                    c => v.push(c),
                }
            }
            value = v;
            rest = &q[end.min(q.len())..];
        } else {
            let end = rest.find(',').unwrap_or(rest.len());
            value = rest[..end].trim().to_string();
            rest = &rest[end..];
        }
        rest = rest.trim_start().trim_start_matches(',').trim_start();
        out.insert(key, value);
    }
    out
}

fn scheme_params(header: &str) -> Result<HashMap<String, String>, DigestError> {
    let h = header.trim();
    match h.split_once(char::is_whitespace) {
        Some((scheme, rest)) if scheme.eq_ignore_ascii_case("digest") => Ok(params(rest)),
        _ => Err(DigestError::NotDigest(h.chars().take(60).collect())),
    }
}

fn quote(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}

impl Challenge {
    /// Parse a `WWW-Authenticate` value.
    pub fn parse(header: &str) -> Result<Challenge, DigestError> {
        let p = scheme_params(header)?;
        let algorithm = match p.get("algorithm") {
            None => Algorithm::Md5,
            Some(a) => Algorithm::parse(a).ok_or_else(|| DigestError::Algorithm(a.clone()))?,
        };
        let qop_auth = match p.get("qop") {
            None => false,
            Some(q) if q.split(',').any(|o| o.trim().eq_ignore_ascii_case("auth")) => true,
            Some(q) => return Err(DigestError::Qop(q.clone())),
        };
        Ok(Challenge {
            realm: p.get("realm").cloned().ok_or(DigestError::Missing("realm"))?,
            nonce: p.get("nonce").cloned().ok_or(DigestError::Missing("nonce"))?,
            opaque: p.get("opaque").cloned(),
            algorithm,
            qop_auth,
            stale: p.get("stale").is_some_and(|s| s.eq_ignore_ascii_case("true")),
        })
    }

    /// The header value a server sends (the mock's).
    pub fn header(&self) -> String {
        let mut h = format!(
            "Digest realm={}, nonce={}, algorithm={}",
            quote(&self.realm),
            quote(&self.nonce),
            self.algorithm.as_str()
        );
        if self.qop_auth {
            h.push_str(", qop=\"auth\"");
        }
        if let Some(o) = &self.opaque {
            h.push_str(&format!(", opaque={}", quote(o)));
        }
        if self.stale {
            h.push_str(", stale=true");
        }
        h
    }

    /// The `Authorization` value for `method uri` as `user`, the `nc`-th use of this nonce.
    pub fn authorize(
        &self,
        user: &str,
        password: &str,
        method: &str,
        uri: &str,
        nc: u32,
        cnonce: &str,
    ) -> String {
        let a = Answer {
            user: user.to_string(),
            realm: self.realm.clone(),
            nonce: self.nonce.clone(),
            uri: uri.to_string(),
            algorithm: self.algorithm,
            qop_auth: self.qop_auth,
            nc: format!("{nc:08x}"),
            cnonce: cnonce.to_string(),
            opaque: self.opaque.clone(),
            response: String::new(),
        };
        let response = a.expected(password, method);
        let mut h = format!(
            "Digest username={}, realm={}, nonce={}, uri={}, algorithm={}, response={}",
            quote(user),
            quote(&self.realm),
            quote(&self.nonce),
            quote(uri),
            self.algorithm.as_str(),
            quote(&response)
        );
        if self.qop_auth {
            h.push_str(&format!(", qop=auth, nc={}, cnonce={}", a.nc, quote(cnonce)));
        }
        if let Some(o) = &self.opaque {
            h.push_str(&format!(", opaque={}", quote(o)));
        }
        h
    }
}

/// A client's `Authorization: Digest …` answer, as a server reads it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Answer {
    /// Who.
    pub user: String,
    /// The realm answered.
    pub realm: String,
    /// The server's nonce answered.
    pub nonce: String,
    /// The request target the answer covers.
    pub uri: String,
    /// The hash.
    pub algorithm: Algorithm,
    /// `qop=auth` used.
    pub qop_auth: bool,
    /// Nonce count, 8 hex digits.
    pub nc: String,
    /// The client's nonce.
    pub cnonce: String,
    /// As the server gave it.
    pub opaque: Option<String>,
    /// The client's response hash.
    pub response: String,
}

impl Answer {
    /// Parse an `Authorization` value.
    pub fn parse(header: &str) -> Result<Answer, DigestError> {
        let p = scheme_params(header)?;
        let get = |k: &'static str| p.get(k).cloned().ok_or(DigestError::Missing(k));
        let algorithm = match p.get("algorithm") {
            None => Algorithm::Md5,
            Some(a) => Algorithm::parse(a).ok_or_else(|| DigestError::Algorithm(a.clone()))?,
        };
        let qop_auth = match p.get("qop") {
            None => false,
            Some(q) if q.eq_ignore_ascii_case("auth") => true,
            Some(q) => return Err(DigestError::Qop(q.clone())),
        };
        Ok(Answer {
            user: get("username")?,
            realm: get("realm")?,
            nonce: get("nonce")?,
            uri: get("uri")?,
            algorithm,
            qop_auth,
            nc: if qop_auth { get("nc")? } else { String::new() },
            cnonce: if qop_auth { get("cnonce")? } else { String::new() },
            opaque: p.get("opaque").cloned(),
            response: get("response")?,
        })
    }

    /// The response a client knowing `password` computes for `method` (RFC 7616 §3.4.1).
    pub fn expected(&self, password: &str, method: &str) -> String {
        let alg = self.algorithm;
        let mut ha1 = alg.hash(&format!("{}:{}:{password}", self.user, self.realm));
        if alg.sess() {
            ha1 = alg.hash(&format!("{ha1}:{}:{}", self.nonce, self.cnonce));
        }
        let ha2 = alg.hash(&format!("{method}:{}", self.uri));
        if self.qop_auth {
            alg.hash(&format!("{ha1}:{}:{}:{}:auth:{ha2}", self.nonce, self.nc, self.cnonce))
        } else {
            alg.hash(&format!("{ha1}:{}:{ha2}", self.nonce))
        }
    }

    /// Whether this answer proves `password` for `method` (compared in constant time).
    pub fn verifies(&self, password: &str, method: &str) -> bool {
        let want = self.expected(password, method);
        want.len() == self.response.len()
            && want.bytes().zip(self.response.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rfc_7616_md5_example_gives_its_response() {
        // RFC 7616 §3.9.1: user Mufasa, password "Circle of Life", GET /dir/index.html.
        let c = Challenge::parse(
            r#"Digest realm="http-auth@example.org", qop="auth, auth-int", algorithm=MD5, nonce="7ypf/xlj9XXwfDPEoM4URrv/xwf94BcCAzFZH4GiTo0v", opaque="FQhe/qaU925kfnzjCev0ciny7QMkPqMAFRtzCUYo5tdS""#,
        )
        .unwrap();
        assert!(c.qop_auth && c.algorithm == Algorithm::Md5 && !c.stale);
        let h = c.authorize(
            "Mufasa",
            "Circle of Life",
            "GET",
            "/dir/index.html",
            1,
            "f2/wE4q74E6zIJEtWaHKaf5wv/H5QzzpXusqGemxURZJ",
        );
        let a = Answer::parse(&h).unwrap();
        assert_eq!(a.response, "8ca523f5e9506fed4657c9700eebdbec");
        assert!(a.verifies("Circle of Life", "GET"));
        assert!(!a.verifies("circle of life", "GET"));
        assert!(!a.verifies("Circle of Life", "POST"));
        // SHA-256, same example.
        let mut s = c.clone();
        s.algorithm = Algorithm::Sha256;
        let a = Answer::parse(&s.authorize(
            "Mufasa",
            "Circle of Life",
            "GET",
            "/dir/index.html",
            1,
            "f2/wE4q74E6zIJEtWaHKaf5wv/H5QzzpXusqGemxURZJ",
        ))
        .unwrap();
        assert_eq!(a.response, "753927fa0e85d155564e2e272a28d1802ca10daf4496794697cf8db5856cb6c1");
    }

    #[test]
    fn challenges_round_trip_and_bad_ones_are_named() {
        let c = Challenge {
            realm: "Printer \"API\"".into(),
            nonce: "abc".into(),
            opaque: Some("o".into()),
            algorithm: Algorithm::Md5Sess,
            qop_auth: true,
            stale: true,
        };
        assert_eq!(Challenge::parse(&c.header()).unwrap(), c);
        assert!(matches!(Challenge::parse("Basic realm=\"x\""), Err(DigestError::NotDigest(_))));
        assert_eq!(Challenge::parse("Digest nonce=\"n\""), Err(DigestError::Missing("realm")));
        assert!(matches!(
            Challenge::parse("Digest realm=\"r\", nonce=\"n\", qop=\"auth-int\""),
            Err(DigestError::Qop(_))
        ));
        // Without qop: the RFC 2069 form, verified the same way.
        let plain = Challenge { qop_auth: false, opaque: None, algorithm: Algorithm::Md5, ..c };
        let a = Answer::parse(&plain.authorize("maker", "pw", "POST", "/api/job", 1, "x")).unwrap();
        assert!(a.cnonce.is_empty() && a.verifies("pw", "POST"));
    }
}
