//! Message routing between links, as mavlink-router does it: learn on which
//! port each (system, component) was last heard; send broadcasts to every
//! other port, addressed messages only where their target lives, and never
//! back where a message came from. A port is whatever the caller uses to
//! name one peer on one link.

use std::collections::HashMap;
use std::hash::Hash;

#[derive(Debug, Clone)]
pub struct RouteTable<P> {
    /// Every port each (system, component) was heard on, as mavlink-router
    /// keeps it: two ground stations with the same ids both get their answers.
    seen: HashMap<(u8, u8), Vec<P>>,
}

impl<P> Default for RouteTable<P> {
    fn default() -> Self {
        RouteTable {
            seen: HashMap::new(),
        }
    }
}

impl<P: Copy + Eq + Hash> RouteTable<P> {
    pub fn learn(&mut self, system: u8, component: u8, port: P) {
        let v = self.seen.entry((system, component)).or_default();
        if !v.contains(&port) {
            v.push(port);
        }
    }

    /// (system, component) lives on this port only (the vehicle, once
    /// heard on the FCU link: earlier claims from elsewhere are dropped).
    pub fn claim(&mut self, system: u8, component: u8, port: P) {
        self.seen.insert((system, component), vec![port]);
    }

    /// Forget every route through a port (a peer that went silent).
    pub fn forget_port(&mut self, port: P) {
        for v in self.seen.values_mut() {
            v.retain(|p| *p != port);
        }
        self.seen.retain(|_, v| !v.is_empty());
    }

    pub fn ports_of(&self, system: u8, component: u8) -> &[P] {
        self.seen
            .get(&(system, component))
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// Where a message from `from` with `target` (system, component) goes,
    /// among `ports`. Target system 0 (or none) is a broadcast; component 0
    /// means every component of that system. A known system whose component
    /// was never heard is reached through the system's ports. An unknown
    /// system is reached nowhere.
    pub fn destinations(&self, from: Option<P>, target: Option<(u8, u8)>, ports: &[P]) -> Vec<P> {
        let others = ports.iter().copied().filter(|p| Some(*p) != from);
        match target {
            None | Some((0, _)) => others.collect(),
            Some((sys, comp)) => {
                let exact = if comp == 0 {
                    &[][..]
                } else {
                    self.ports_of(sys, comp)
                };
                let want: Vec<P> = if !exact.is_empty() {
                    exact.to_vec()
                } else {
                    let mut v: Vec<P> = Vec::new();
                    for ((s, _), ps) in &self.seen {
                        if *s == sys {
                            for p in ps {
                                if !v.contains(p) {
                                    v.push(*p);
                                }
                            }
                        }
                    }
                    v
                };
                others.filter(|p| want.contains(p)).collect()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcasts_go_everywhere_but_back() {
        let mut t = RouteTable::default();
        t.learn(1, 1, 0);
        t.learn(255, 190, 1);
        t.learn(254, 190, 2);
        let ports = [0, 1, 2];
        assert_eq!(t.destinations(Some(0), None, &ports), vec![1, 2]);
        assert_eq!(t.destinations(Some(1), Some((0, 0)), &ports), vec![0, 2]);
        assert_eq!(t.destinations(None, None, &ports), vec![0, 1, 2]);
    }

    #[test]
    fn addressed_messages_go_only_where_the_target_lives() {
        let mut t = RouteTable::default();
        t.learn(1, 1, 0);
        t.learn(1, 154, 3);
        t.learn(255, 190, 1);
        t.learn(254, 190, 2);
        let ports = [0, 1, 2, 3];
        assert_eq!(t.destinations(Some(1), Some((1, 1)), &ports), vec![0]);
        assert_eq!(t.destinations(Some(0), Some((255, 190)), &ports), vec![1]);
        // Component 0: every port the system is on.
        let mut all = t.destinations(Some(1), Some((1, 0)), &ports);
        all.sort();
        assert_eq!(all, vec![0, 3]);
        // Unknown system: nowhere. Unknown component of a known system: its ports.
        assert!(t.destinations(Some(1), Some((9, 1)), &ports).is_empty());
        assert_eq!(t.destinations(Some(0), Some((255, 7)), &ports), vec![1]);
        // Never back to the sender, even when addressed there.
        assert!(t.destinations(Some(1), Some((255, 190)), &ports).is_empty());
        // A silent peer is forgotten.
        t.forget_port(1);
        assert!(t.destinations(Some(0), Some((255, 190)), &ports).is_empty());
        // A claim replaces every other port of that id.
        t.learn(1, 1, 2);
        t.claim(1, 1, 0);
        assert_eq!(t.ports_of(1, 1), &[0]);
        // Two ground stations with the same ids: both get what is addressed to them.
        t.learn(255, 190, 1);
        t.learn(255, 190, 2);
        assert_eq!(
            t.destinations(Some(0), Some((255, 190)), &ports),
            vec![1, 2]
        );
    }
}
