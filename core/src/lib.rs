//! What every psqd process needs: seeding, the environment spec, and (as they land) the
//! model, the priority math and the wire types.

pub mod acting;
pub mod credential;
pub mod durable;
pub mod export;
pub mod fault;
pub mod host;
pub mod nn;
pub mod peer_text;
pub mod policy;
pub mod priority;
pub mod rng;
pub mod secret;
pub mod spec;
pub mod weights;
pub mod wire;

pub use rng::Rng;
pub use spec::EnvSpec;
pub use wire::{Transition, WireDims};
