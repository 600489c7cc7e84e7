//! Skyhook's wire contract.
//!
//! Every message that crosses the bus is one of the structs in [`messages`], encoded with
//! [postcard](https://docs.rs/postcard) and published on one of the keys in [`keys`]. The
//! language-neutral description of the same contract lives in the repository's `schemas/`
//! folder; a test ties the two together so neither can change alone.
//!
//! postcard is positional: field order and enum variant order *are* the protocol. A layout
//! change therefore bumps [`SCHEMA_VERSION`], and [`decode`] refuses any other version.

pub mod codec;
pub mod keys;
pub mod messages;
pub mod validate;

pub use codec::{decode, decode_any, encode, AnyMessage, DecodeError};
pub use keys::{DroneId, InvalidDroneId, Topic};
pub use messages::*;
pub use validate::{InvalidField, Validate};

/// Version of the message layouts in this crate. Every [`Header`] carries it; a receiver
/// refuses messages of any other version instead of misreading them.
pub const SCHEMA_VERSION: u16 = 4;

/// A message that may be published on the bus.
pub trait Message:
    serde::Serialize + serde::de::DeserializeOwned + Validate + Clone + Send + Sync + 'static
{
    /// The message's name in `schemas/messages.toml`.
    const NAME: &'static str;
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
}
