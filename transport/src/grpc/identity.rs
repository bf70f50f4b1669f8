//! Which actor a stream of transitions is: the actor shows the credential the coordinator
//! gave it (`psqd_core::credential`) in each stream's metadata, and the learner takes from
//! that stream the batches of that actor only, while its credential is the latest the
//! learner has seen for it. The actors' token lets a caller stream at all; the credential
//! makes it one actor.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, RwLock};

use psqd_core::credential::{Credentials, Issued};
use psqd_core::secret::Secret;
use tonic::metadata::MetadataMap;

use crate::TransportError;

/// Metadata entry that carries the actor's credential.
pub const CREDENTIAL_METADATA: &str = "psqd-actor-credential";

/// The actor's current credential, shared by its heartbeat (which renews it when the actor
/// joins again) and its stream to the learner (which shows it at each connect).
#[derive(Debug, Clone, Default)]
pub struct ActorCredential(Arc<RwLock<Secret>>);

impl ActorCredential {
    pub fn new(credential: Secret) -> Self {
        Self(Arc::new(RwLock::new(credential)))
    }

    /// The credential as of now.
    pub fn get(&self) -> Secret {
        self.0.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Replaces it (the coordinator gave a new one).
    pub fn set(&self, credential: Secret) {
        *self.0.write().unwrap_or_else(|p| p.into_inner()) = credential;
    }
}

impl PartialEq for ActorCredential {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0) || self.get() == other.get()
    }
}

/// Sets `credential` in a request's metadata.
pub(super) fn show(
    metadata: &mut MetadataMap,
    credential: &ActorCredential,
) -> Result<(), TransportError> {
    let value = credential
        .get()
        .expose()
        .parse()
        .map_err(|_| TransportError::Config {
            key: "actor credential",
            detail: "the credential is not valid ASCII metadata".into(),
        })?;
    metadata.insert(CREDENTIAL_METADATA, value);
    Ok(())
}

/// Streams one actor may have open at once: its stream, and the one that replaces it after a
/// reconnect while the server has not yet seen the old one go.
pub(super) const STREAMS_PER_ACTOR: usize = 2;

/// The learner's side: checks streams' credentials, remembers each actor's latest epoch and
/// counts its open streams.
#[derive(Debug)]
pub(super) struct Identities {
    credentials: Credentials,
    latest: Mutex<HashMap<u32, u64>>,
    open: Mutex<HashMap<u32, usize>>,
}

/// One open stream of an actor; dropped when the stream ends.
#[derive(Debug)]
pub(super) struct Claim {
    pub(super) who: Issued,
    identities: Arc<Identities>,
}

impl Drop for Claim {
    fn drop(&mut self) {
        let mut open = self
            .identities
            .open
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if let Some(n) = open.get_mut(&self.who.actor_id) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.who.actor_id);
            }
        }
    }
}

impl Identities {
    pub(super) fn new(credentials: Credentials) -> Self {
        Self {
            credentials,
            latest: Mutex::new(HashMap::new()),
            open: Mutex::new(HashMap::new()),
        }
    }

    /// The stream with this metadata, claimed for its actor: a valid credential, not older than
    /// the latest one of its actor (which it then becomes, if newer), and at most
    /// [`STREAMS_PER_ACTOR`] open streams of that actor.
    pub(super) fn claim(self: &Arc<Self>, metadata: &MetadataMap) -> Result<Claim, TransportError> {
        let who = self.admit(metadata)?;
        let mut open = self.open.lock().unwrap_or_else(|p| p.into_inner());
        let n = open.entry(who.actor_id).or_insert(0);
        if *n >= STREAMS_PER_ACTOR {
            return Err(TransportError::Credential(format!(
                "actor {} already has {STREAMS_PER_ACTOR} open streams",
                who.actor_id
            )));
        }
        *n += 1;
        Ok(Claim {
            who,
            identities: Arc::clone(self),
        })
    }

    /// Who the stream with this metadata is: a valid credential, not older than the latest
    /// one of its actor (which it then becomes, if newer).
    fn admit(&self, metadata: &MetadataMap) -> Result<Issued, TransportError> {
        let text = match metadata.get(CREDENTIAL_METADATA).map(|v| v.to_str()) {
            None => "",
            Some(Ok(text)) => text,
            Some(Err(_)) => return Err(TransportError::Credential("not ASCII".into())),
        };
        let issued = self
            .credentials
            .verify(text)
            .map_err(|e| TransportError::Credential(e.to_string()))?;
        let mut latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        let epoch = latest.entry(issued.actor_id).or_insert(issued.epoch);
        if issued.epoch < *epoch {
            return Err(TransportError::Credential(format!(
                "actor {}'s credential was replaced by a later registration",
                issued.actor_id
            )));
        }
        *epoch = issued.epoch;
        Ok(issued)
    }

    /// Whether `who` is still its actor's latest credential (a batch of a replaced one, on a
    /// stream opened before, is refused).
    pub(super) fn current(&self, who: Issued) -> Result<(), TransportError> {
        let latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        match latest.get(&who.actor_id) {
            Some(&epoch) if epoch > who.epoch => Err(TransportError::Credential(format!(
                "actor {}'s credential was replaced by a later registration",
                who.actor_id
            ))),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metadata(credential: &Secret) -> MetadataMap {
        let mut md = MetadataMap::new();
        show(&mut md, &ActorCredential::new(credential.clone())).unwrap();
        md
    }

    #[test]
    fn a_stream_is_the_actor_its_latest_credential_names() {
        let c = Credentials::new(&Secret::new("ctl"), "r1");
        let ids = Identities::new(Credentials::new(&Secret::new("ctl"), "r1"));
        let first = ids.admit(&metadata(&c.issue(3, 5))).unwrap();
        assert_eq!((first.actor_id, first.epoch), (3, 5));
        assert!(ids.current(first).is_ok());
        assert!(matches!(
            ids.admit(&MetadataMap::new()),
            Err(TransportError::Credential(_))
        ));
        let forged = Credentials::new(&Secret::new("actors-token"), "r1").issue(3, 9);
        assert!(ids.admit(&metadata(&forged)).is_err());
        // A later registration of actor 3 replaces the first: its streams' batches are refused,
        // and it cannot open another one.
        let later = ids.admit(&metadata(&c.issue(3, 6))).unwrap();
        assert!(ids.current(later).is_ok());
        assert!(ids.current(first).is_err());
        assert!(ids.admit(&metadata(&c.issue(3, 5))).is_err());
        assert!(
            ids.admit(&metadata(&c.issue(4, 1))).is_ok(),
            "another actor"
        );
    }

    #[test]
    fn an_actor_holds_at_most_two_streams_and_a_closed_one_frees_its_place() {
        let c = Credentials::new(&Secret::new("ctl"), "r1");
        let ids = Arc::new(Identities::new(Credentials::new(&Secret::new("ctl"), "r1")));
        let md = metadata(&c.issue(7, 1));
        let first = ids.claim(&md).unwrap();
        let _second = ids.claim(&md).unwrap();
        assert!(matches!(ids.claim(&md), Err(TransportError::Credential(_))));
        assert!(
            ids.claim(&metadata(&c.issue(8, 1))).is_ok(),
            "another actor"
        );
        drop(first);
        assert!(ids.claim(&md).is_ok(), "a closed stream frees its place");
    }

    #[test]
    fn a_shared_credential_changes_for_every_holder() {
        let a = ActorCredential::new(Secret::new("one"));
        let b = a.clone();
        b.set(Secret::new("two"));
        assert_eq!(a.get().expose(), "two");
        assert_eq!(a, b);
    }
}
