//! A bounded least-recently-used cache of instructions' text features, keyed by the
//! normalised instruction, so that a repeated instruction costs no text-encoder forward.
use std::collections::HashMap;

use super::reward_model::InstructionFeatures;

/// Default number of instructions kept.
pub const DEFAULT_TEXT_CACHE_ENTRIES: usize = 256;

/// LRU by count: inserting into a full cache evicts the entry used longest ago.
#[derive(Debug)]
pub struct TextCache {
    capacity: usize,
    tick: u64,
    entries: HashMap<String, (InstructionFeatures, u64)>,
    hits: u64,
    misses: u64,
}

impl Default for TextCache {
    fn default() -> Self {
        Self::new(DEFAULT_TEXT_CACHE_ENTRIES)
    }
}

impl TextCache {
    /// A cache of at most `capacity` entries (0 disables it).
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            tick: 0,
            entries: HashMap::new(),
            hits: 0,
            misses: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// (hits, misses) since creation.
    pub fn stats(&self) -> (u64, u64) {
        (self.hits, self.misses)
    }

    /// The features of `key`, marking it used.
    pub fn get(&mut self, key: &str) -> Option<InstructionFeatures> {
        self.tick += 1;
        let tick = self.tick;
        match self.entries.get_mut(key) {
            Some((f, used)) => {
                *used = tick;
                self.hits += 1;
                Some(f.clone())
            }
            None => {
                self.misses += 1;
                None
            }
        }
    }

    /// Stores `features` under `key`, evicting the least recently used entry when full.
    pub fn insert(&mut self, key: String, features: InstructionFeatures) {
        if self.capacity == 0 {
            return;
        }
        self.tick += 1;
        if !self.entries.contains_key(&key) && self.entries.len() >= self.capacity {
            if let Some(oldest) = self
                .entries
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| k.clone())
            {
                self.entries.remove(&oldest);
            }
        }
        self.entries.insert(key, (features, self.tick));
    }

    /// Whether `key` is held (without marking it used).
    pub fn contains(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }

    /// Drops every entry (the text side of the model changed, e.g. a training step).
    pub fn clear(&mut self) {
        self.entries.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    fn feats(v: f32) -> InstructionFeatures {
        InstructionFeatures {
            text: Tensor::new(&[v], &Device::Cpu).expect("tensor"),
            failures: None,
        }
    }

    #[test]
    fn evicts_the_least_recently_used_entry() {
        let mut c = TextCache::new(2);
        c.insert("a".into(), feats(1.0));
        c.insert("b".into(), feats(2.0));
        assert!(c.get("a").is_some()); // b is now the oldest
        c.insert("c".into(), feats(3.0));
        assert_eq!(c.len(), 2);
        assert!(c.contains("a") && c.contains("c") && !c.contains("b"));
        assert_eq!(c.stats(), (1, 0));
        assert!(c.get("b").is_none());
        assert_eq!(c.stats(), (1, 1));
        let mut off = TextCache::new(0);
        off.insert("a".into(), feats(1.0));
        assert!(off.is_empty());
    }
}
