//! How instructions compare: the one canonical form of a task text, used to match failure-prompt
//! pools, cache text features, group episodes by task and select splits. Lower case, white
//! space trimmed and runs of it collapsed to single spaces (`"  Closing   DRAWER"` →
//! `"closing drawer"`). The Python client's `episodes.normalize_task` is the same rule.

/// The canonical form of an instruction (see the module header).
pub fn normalize(text: &str) -> String {
    text.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase()
}

#[cfg(test)]
mod tests {
    #[test]
    fn case_and_spacing_do_not_matter() {
        assert_eq!(
            super::normalize("  Pushing   cup\tfrom LEFT to right "),
            "pushing cup from left to right"
        );
        assert_eq!(super::normalize(""), "");
    }
}
