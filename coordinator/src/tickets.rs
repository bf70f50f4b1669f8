//! Spawn tickets: the secret the supervisor gives each actor process it starts, so that the
//! slot it spawns for is taken by that process and no other. A slot without a ticket (one an
//! actor from another host joins) takes any holder of the actors' token while it is free.
//! Pure state; the supervisor hands each ticket to its child through a file of its own.

use psqd_core::secret::{RandomError, Secret, random_token};
use std::collections::BTreeMap;
use std::sync::Mutex;

/// The current ticket of each spawned slot.
#[derive(Debug, Default)]
pub struct SpawnTickets {
    slots: Mutex<BTreeMap<u32, Secret>>,
}

impl SpawnTickets {
    /// A fresh ticket for slot `id`, for the process about to be started for it; the slot's
    /// earlier ticket no longer admits anyone.
    pub fn renew(&self, id: u32) -> Result<Secret, RandomError> {
        let ticket = Secret::new(random_token()?);
        self.lock().insert(id, ticket.clone());
        Ok(ticket)
    }

    /// Marks slots `ids` as spawned before their first process starts: until its first ticket
    /// is drawn, such a slot admits nobody (its ticket is one nobody was given).
    pub fn reserve(&self, ids: impl IntoIterator<Item = u32>) -> Result<(), RandomError> {
        for id in ids {
            let unknown = Secret::new(random_token()?);
            self.lock().entry(id).or_insert(unknown);
        }
        Ok(())
    }

    /// Whether a caller that `presented` this may register for slot `id`: any caller for a
    /// slot that is not spawned, else only the holder of its current ticket.
    pub fn admits(&self, id: u32, presented: &str) -> bool {
        self.lock().get(&id).is_none_or(|t| t.matches(presented))
    }

    /// Whether `presented` is slot `id`'s current ticket (a spawned slot's own process, e.g.
    /// retrying a registration whose answer it never got).
    pub fn is_current(&self, id: u32, presented: &str) -> bool {
        self.lock().get(&id).is_some_and(|t| t.matches(presented))
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<u32, Secret>> {
        self.slots.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spawned_slot_admits_its_current_ticket_only() {
        let t = SpawnTickets::default();
        assert!(t.admits(0, ""), "not spawned: anyone");
        let first = t.renew(0).unwrap();
        assert!(t.admits(0, first.expose()));
        assert!(!t.admits(0, ""));
        assert!(!t.admits(0, "a guess"));
        let second = t.renew(0).unwrap();
        assert_ne!(first, second);
        assert!(
            !t.admits(0, first.expose()),
            "the old process's ticket is spent"
        );
        assert!(t.admits(0, second.expose()));
        assert!(t.admits(1, ""), "other slots are not touched");
        assert!(t.is_current(0, second.expose()) && !t.is_current(1, ""));
    }

    #[test]
    fn a_reserved_slot_admits_nobody_until_its_first_ticket() {
        let t = SpawnTickets::default();
        t.reserve(0..2).unwrap();
        assert!(!t.admits(0, "") && !t.admits(1, "anything"));
        assert!(t.admits(2, ""), "beyond the spawned ones");
        let first = t.renew(1).unwrap();
        assert!(t.admits(1, first.expose()));
    }
}
