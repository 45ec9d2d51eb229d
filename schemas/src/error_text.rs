//! How both command lines print an error: the message and its causes joined by `: `, as
//! anyhow's `{:#}` does, but leaving out a cause whose text the message before it already
//! shows. Most library errors here print their source themselves (`"{path}: {source}"`, with
//! `source` also their `Error::source`), so `{:#}` printed each such cause twice.

use std::error::Error;

/// The error and its causes joined by `: `, each cause once.
///
/// ```
/// use nrseg_schemas::error_text::chain;
/// #[derive(Debug, thiserror::Error)]
/// #[error("reading ckpt.json: {source}")]
/// struct Read { source: std::io::Error }
/// let e = Read { source: std::io::Error::other("no space left") };
/// assert_eq!(chain(&e), "reading ckpt.json: no space left");
/// ```
pub fn chain(e: &(dyn Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let shown = c.to_string();
        if !text.contains(&shown) {
            text.push_str(": ");
            text.push_str(&shown);
        }
        cause = c.source();
    }
    text
}
