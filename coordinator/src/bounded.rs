//! [`FifoMap`]: a map with a capacity that forgets its oldest entry to make room, for the
//! caches that would otherwise only grow with the campaigns a coordinator has seen (decoded
//! specs, campaigns known to be running). What it forgets is read again from the store.

use std::borrow::Borrow;
use std::collections::{HashMap, VecDeque};
use std::hash::Hash;

/// A map of at most `capacity` entries; inserting a new key into a full map drops the key
/// inserted first.
#[derive(Debug)]
pub(crate) struct FifoMap<K, V> {
    entries: HashMap<K, V>,
    /// The keys of `entries`, oldest first.
    order: VecDeque<K>,
    capacity: usize,
}

impl<K: Eq + Hash + Clone, V> FifoMap<K, V> {
    /// An empty map holding at most `capacity` (at least 1) entries.
    pub(crate) fn new(capacity: usize) -> Self {
        Self {
            entries: HashMap::new(),
            order: VecDeque::new(),
            capacity: capacity.max(1),
        }
    }

    /// The value of `key`.
    pub(crate) fn get<Q>(&self, key: &Q) -> Option<&V>
    where
        K: Borrow<Q>,
        Q: Hash + Eq + ?Sized,
    {
        self.entries.get(key)
    }

    /// Whether `key` is held.
    pub(crate) fn contains_key<Q>(&self, key: &Q) -> bool
    where
        K: Borrow<Q>,
        Q: Hash + Eq + ?Sized,
    {
        self.entries.contains_key(key)
    }

    /// Sets `key` to `value`; a key already held keeps its place in the order.
    pub(crate) fn insert(&mut self, key: K, value: V) {
        if let Some(v) = self.entries.get_mut(&key) {
            *v = value;
            return;
        }
        while self.entries.len() >= self.capacity {
            let Some(oldest) = self.order.pop_front() else {
                break;
            };
            self.entries.remove(&oldest);
        }
        self.order.push_back(key.clone());
        self.entries.insert(key, value);
    }

    /// Every entry, in no particular order.
    pub(crate) fn iter(&self) -> impl Iterator<Item = (&K, &V)> {
        self.entries.iter()
    }

    /// Every value, in no particular order.
    pub(crate) fn values(&self) -> impl Iterator<Item = &V> {
        self.entries.values()
    }

    /// Entries held.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.entries.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_map_forgets_its_oldest_key() {
        let mut m = FifoMap::new(3);
        for k in 0..3 {
            m.insert(k, k * 10);
        }
        // Rewriting a held key neither grows the map nor moves the key.
        m.insert(0, 1);
        assert_eq!((m.len(), m.get(&0)), (3, Some(&1)));
        m.insert(3, 30);
        assert_eq!(m.len(), 3);
        assert!(!m.contains_key(&0), "the oldest key is dropped first");
        for k in 1..=3 {
            assert_eq!(m.get(&k), Some(&(k * 10)));
        }
        for k in 4..1000 {
            m.insert(k, 0);
        }
        assert_eq!(m.len(), 3);
        assert!(m.contains_key(&999) && m.contains_key(&997) && !m.contains_key(&996));
    }
}
