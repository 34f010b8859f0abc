//! The qloop wire protocol (docs/protocol.md).
//!
//! - [`v1`]: the prost types of `proto/qloop/v1/qloop.proto` (package `qloop.v1`).
//! - [`keys`]: the Zenoh key expressions of a run.
//! - [`FILE_DESCRIPTOR_SET`]: the encoded FileDescriptorSet, the MCAP schema of every message.
//! - [`convert`]: conversions between the wire types and `physics` types.

pub mod convert;
pub mod keys;

/// The generated protobuf types of package `qloop.v1`.
#[allow(missing_docs, unreachable_pub, clippy::all)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/qloop.v1.rs"));
}

/// The encoded `google.protobuf.FileDescriptorSet` of `qloop.proto`: the schema data of every
/// MCAP channel (encoding `protobuf`), so standard readers decode the messages.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/qloop_v1_descriptor.bin"));

/// Errors decoding or converting wire messages.
#[derive(Debug, thiserror::Error)]
pub enum MessageError {
    /// The payload is not a valid protobuf encoding of the expected message.
    #[error("cannot decode {message}: {source}")]
    Decode {
        /// Message type name.
        message: &'static str,
        /// The prost error.
        source: prost::DecodeError,
    },
    /// A required field is missing or out of range.
    #[error("invalid {message}: {reason}")]
    Invalid {
        /// Message type name.
        message: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, MessageError>;

/// A protocol message with its full protobuf name (the MCAP schema name).
pub trait Wire: prost::Message + Default + Sized {
    /// Full name, e.g. `qloop.v1.Measurement`.
    const FULL_NAME: &'static str;

    /// Decodes a payload, naming the message type in the error.
    fn decode_bytes(bytes: &[u8]) -> Result<Self> {
        Self::decode(bytes).map_err(|source| MessageError::Decode {
            message: Self::FULL_NAME,
            source,
        })
    }
}

macro_rules! wire {
    ($($t:ident),* $(,)?) => {
        $(impl Wire for v1::$t {
            const FULL_NAME: &'static str = concat!("qloop.v1.", stringify!($t));
        })*
    };
}

wire!(
    EpisodeSpec,
    Measurement,
    Control,
    Truth,
    Outcome,
    LoopStats,
    Active,
    ControllerStatus,
    Timing,
    History,
    SwapRequest,
    SwapReply
);

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;
    use prost::bytes::Bytes;

    #[test]
    fn messages_round_trip() {
        let m = v1::Measurement {
            episode: 3,
            step: 7,
            t: 0.24,
            dr: vec![0.01, -0.2],
            applied: Some(1.5),
            more_applied: vec![-0.5],
            active: "greedy".into(),
            spec_digest: 0xfeed_beef,
        };
        assert_eq!(
            v1::Measurement::decode_bytes(&m.encode_to_vec()).unwrap(),
            m
        );
        let c = v1::Control {
            episode: 3,
            step: 7,
            lambda: vec![1.5],
            controller: "greedy".into(),
        };
        assert_eq!(v1::Control::decode_bytes(&c.encode_to_vec()).unwrap(), c);
        let o = v1::Outcome {
            episode: 1,
            steps: 100,
            final_fidelity: 0.8,
            rejections: vec![v1::Rejection {
                reason: "nan".into(),
                count: 2,
            }],
            ..Default::default()
        };
        assert_eq!(v1::Outcome::decode_bytes(&o.encode_to_vec()).unwrap(), o);
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        let err = v1::Control::decode_bytes(&[0xff, 0xff, 0xff, 0x01]).unwrap_err();
        assert!(err.to_string().contains("qloop.v1.Control"), "{err}");
    }

    #[test]
    fn descriptor_set_names_every_message() {
        let fds = prost_types_fds(FILE_DESCRIPTOR_SET);
        for name in [
            "EpisodeSpec",
            "Measurement",
            "Control",
            "Truth",
            "Outcome",
            "LoopStats",
            "Active",
            "ControllerStatus",
        ] {
            assert!(fds.contains(&name.to_string()), "descriptor lacks {name}");
        }
    }

    /// Message names of the first file of an encoded FileDescriptorSet, parsed by hand
    /// (field 1 = file, in it field 4 = message_type, in that field 1 = name).
    fn prost_types_fds(bytes: &[u8]) -> Vec<String> {
        fn fields(mut b: &[u8]) -> Vec<(u32, Bytes)> {
            let mut out = Vec::new();
            while !b.is_empty() {
                let key = prost::encoding::decode_varint(&mut b).unwrap();
                let (tag, wt) = ((key >> 3) as u32, key & 7);
                match wt {
                    0 => {
                        prost::encoding::decode_varint(&mut b).unwrap();
                    }
                    2 => {
                        let len = prost::encoding::decode_varint(&mut b).unwrap() as usize;
                        out.push((tag, Bytes::copy_from_slice(&b[..len])));
                        b = &b[len..];
                    }
                    other => panic!("unexpected wire type {other}"),
                }
            }
            out
        }
        let file = fields(bytes).into_iter().find(|(t, _)| *t == 1).unwrap().1;
        fields(&file)
            .into_iter()
            .filter(|(t, _)| *t == 4)
            .filter_map(|(_, m)| {
                fields(&m)
                    .into_iter()
                    .find(|(t, _)| *t == 1)
                    .map(|(_, n)| String::from_utf8(n.to_vec()).unwrap())
            })
            .collect()
    }
}
