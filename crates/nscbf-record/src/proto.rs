//! The nscbf channels' protobuf messages, generated at build time from `proto/nscbf/*.proto` (the source
//! of truth, field numbers stable), and their foxglove [`Encode`] implementations. Every schema record
//! stores [`DESCRIPTORS`], the FileDescriptorSet of all nscbf files with their imports.

#![allow(missing_docs, clippy::all)] // generated code: the .proto files carry the documentation

use foxglove::{Encode, Schema};

include!(concat!(env!("OUT_DIR"), "/nscbf.rs"));

/// FileDescriptorSet of proto/nscbf/*.proto and their imports (google/protobuf/timestamp.proto).
pub const DESCRIPTORS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/nscbf_descriptors.bin"));

macro_rules! protobuf_channel {
    ($($ty:ident => $name:literal),* $(,)?) => {$(
        impl Encode for $ty {
            type Error = prost::EncodeError;

            fn get_schema() -> Option<Schema> {
                Some(Schema::new($name, "protobuf", DESCRIPTORS))
            }

            fn get_message_encoding() -> String {
                "protobuf".to_string()
            }

            fn encode(&self, buf: &mut impl foxglove::bytes::BufMut) -> Result<(), prost::EncodeError> {
                prost::Message::encode(self, buf)
            }

            fn encoded_len(&self) -> Option<usize> {
                Some(prost::Message::encoded_len(self))
            }
        }
    )*};
}

protobuf_channel! {
    NominalTelemetry => "nscbf.NominalTelemetry",
    SafetyTelemetry => "nscbf.SafetyTelemetry",
    Truth => "nscbf.Truth",
}
