//! nuScenes record tokens.
//!
//! Every nuScenes table token is 32 lowercase hex digits (a UUID without dashes). Holding them as
//! a `u128` instead of a `String` makes the index of v1.0-trainval (millions of references) a
//! fraction of the size and makes joins integer comparisons.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A 128-bit nuScenes token, written on disk as 32 lowercase hex digits.
///
/// ```
/// use nrseg_schemas::Token;
/// let t: Token = "ca9a282c9e77460f8360f564131a8af5".parse().unwrap();
/// assert_eq!(t.to_string(), "ca9a282c9e77460f8360f564131a8af5");
/// assert!("not-a-token".parse::<Token>().is_err());
/// ```
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct Token(pub u128);

/// A string that is not a 32-digit hex token.
#[derive(Debug, Clone, thiserror::Error)]
#[error("`{0}` is not a nuScenes token (expected 32 hex digits)")]
pub struct TokenParseError(pub String);

impl FromStr for Token {
    type Err = TokenParseError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.len() != 32 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(TokenParseError(s.to_owned()));
        }
        u128::from_str_radix(s, 16).map(Token).map_err(|_| TokenParseError(s.to_owned()))
    }
}

impl fmt::Display for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:032x}", self.0)
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Token({self})")
    }
}

impl Serialize for Token {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Token {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = Token;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a 32-digit hex nuScenes token")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Token, E> {
                v.parse().map_err(E::custom)
            }
        }
        deserializer.deserialize_str(Visitor)
    }
}

/// Serde adapter for the `prev` / `next` links, which nuScenes writes as `""` at the ends of a
/// chain. Use with `#[serde(with = "nrseg_schemas::token::link")]` on an `Option<Token>`.
pub mod link {
    use super::Token;
    use serde::{Deserialize, Deserializer, Serializer};

    /// Writes `None` as `""`.
    pub fn serialize<S: Serializer>(v: &Option<Token>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(t) => s.collect_str(t),
            None => s.serialize_str(""),
        }
    }

    /// Reads `""` (or `null`) as `None`.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Token>, D::Error> {
        let s: Option<std::borrow::Cow<'de, str>> = Option::deserialize(d)?;
        match s.as_deref() {
            None | Some("") => Ok(None),
            Some(v) => v.parse().map(Some).map_err(serde::de::Error::custom),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_through_json_and_keeps_leading_zeros() {
        let t: Token = serde_json::from_str("\"000000000000000000000000000000ff\"").unwrap();
        assert_eq!(t.0, 255);
        assert_eq!(serde_json::to_string(&t).unwrap(), "\"000000000000000000000000000000ff\"");
    }

    #[test]
    fn rejects_wrong_length_and_non_hex() {
        assert!("abc".parse::<Token>().is_err());
        assert!("g0000000000000000000000000000000".parse::<Token>().is_err());
        assert!(serde_json::from_str::<Token>("\"1\"").is_err());
    }

    #[test]
    fn empty_links_are_none() {
        #[derive(serde::Deserialize, serde::Serialize)]
        struct L {
            #[serde(with = "link")]
            prev: Option<Token>,
        }
        let l: L = serde_json::from_str(r#"{"prev": ""}"#).unwrap();
        assert!(l.prev.is_none());
        assert_eq!(serde_json::to_string(&l).unwrap(), r#"{"prev":""}"#);
    }
}
