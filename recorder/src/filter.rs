//! `--topics` / `--exclude`: which bus topics a recorder records or a replay republishes.

use regex::Regex;

use crate::error::{RecorderError, Result};

/// Include/exclude regexes over bus topic names; an empty include list includes everything.
/// Patterns match the whole name (`scene|plan`, `test_.*`).
#[derive(Debug, Clone, Default)]
pub struct TopicFilter {
    include: Vec<Regex>,
    exclude: Vec<Regex>,
}

fn compile(patterns: &[String]) -> Result<Vec<Regex>> {
    patterns
        .iter()
        .map(|p| {
            Regex::new(&format!("^(?:{p})$")).map_err(|source| RecorderError::Pattern {
                pattern: p.clone(),
                source,
            })
        })
        .collect()
}

impl TopicFilter {
    pub fn new(include: &[String], exclude: &[String]) -> Result<TopicFilter> {
        Ok(TopicFilter {
            include: compile(include)?,
            exclude: compile(exclude)?,
        })
    }

    pub fn accepts(&self, topic: &str) -> bool {
        (self.include.is_empty() || self.include.iter().any(|r| r.is_match(topic)))
            && !self.exclude.iter().any(|r| r.is_match(topic))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn include_and_exclude_match_whole_names() {
        let f = TopicFilter::new(&["scene|plan".into(), "map".into()], &["plan".into()]).unwrap();
        assert!(f.accepts("scene"));
        assert!(f.accepts("map"));
        assert!(!f.accepts("plan"));
        assert!(!f.accepts("scene2"));
        let all = TopicFilter::new(&[], &["test_.*".into()]).unwrap();
        assert!(all.accepts("weights"));
        assert!(!all.accepts("test_latest"));
        assert!(TopicFilter::new(&["(".into()], &[]).is_err());
    }
}
