//! How an error reads: its chain of causes as one sentence, for the one line a binary prints
//! (the binaries print it; the library only builds the text).

/// An error and its causes as one line: `what: why: root cause`. A cause whose text an outer
/// message already contains (a Display that embeds its source) is not repeated, and line breaks
/// inside a message are folded, so that every cause appears exactly once.
pub fn error_sentence<'a>(
    causes: impl IntoIterator<Item = &'a (dyn std::error::Error + 'static)>,
) -> String {
    join_causes(causes.into_iter().map(ToString::to_string))
}

/// [`error_sentence`] of a plain error and its `source()` chain.
pub fn error_chain_sentence(error: &dyn std::error::Error) -> String {
    let mut texts = vec![error.to_string()];
    let mut cause = error.source();
    while let Some(inner) = cause {
        texts.push(inner.to_string());
        cause = inner.source();
    }
    join_causes(texts.into_iter())
}

fn join_causes(texts: impl Iterator<Item = String>) -> String {
    let mut sentence = String::new();
    for text in texts {
        let text = text
            .lines()
            .map(str::trim)
            .filter(|line| !line.is_empty())
            .collect::<Vec<_>>()
            .join(" ");
        if text.is_empty() || sentence.contains(&text) {
            continue;
        }
        if !sentence.is_empty() {
            sentence.push_str(": ");
        }
        sentence.push_str(&text);
    }
    sentence
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("cannot open the log: {0}")]
    struct Repeating(#[source] std::io::Error);

    #[derive(Debug, thiserror::Error)]
    #[error("cannot open the log")]
    struct Clean(#[source] std::io::Error);

    #[derive(Debug, thiserror::Error)]
    #[error("while replaying")]
    struct Replaying<E: std::error::Error + 'static>(#[source] E);

    #[derive(Debug, thiserror::Error)]
    #[error("first line\n  second line\n")]
    struct MultiLine;

    fn root() -> std::io::Error {
        std::io::Error::from_raw_os_error(21)
    }

    #[test]
    fn every_cause_appears_once_in_one_line() {
        let expected = format!("while replaying: cannot open the log: {}", root());
        assert_eq!(
            error_chain_sentence(&Replaying(Repeating(root()))),
            expected
        );
        assert_eq!(error_chain_sentence(&Replaying(Clean(root()))), expected);
        assert_eq!(error_chain_sentence(&MultiLine), "first line second line");
        assert_eq!(
            error_chain_sentence(&Repeating(root())),
            format!("cannot open the log: {}", root())
        );
    }
}
