//! Property tests of every decoder: arbitrary bytes, mutated valid messages and round trips.
//! Bounded (proptest's 256 cases per property), so they run in the normal test suite.

use proptest::prelude::*;
use skyhook_msgs::keys::ALL_TOPICS;
use skyhook_msgs::*;

fn finite() -> impl Strategy<Value = f64> {
    -1e6f64..1e6
}

fn velocity_command() -> impl Strategy<Value = VelocityCommand> {
    (
        any::<u64>(),
        any::<u64>(),
        finite(),
        finite(),
        finite(),
        finite(),
        1u32..=MAX_COMMAND_TTL_MS,
        "[a-z]{1,16}/[0-9a-f]{1,16}",
    )
        .prop_map(
            |(seq, tick, x, y, z, yaw, ttl_ms, sender)| VelocityCommand {
                header: Header {
                    seq,
                    ..Header::default()
                },
                tick,
                velocity: Velocity3 {
                    x_mps: x,
                    y_mps: y,
                    z_mps: z,
                },
                yaw_rate_radps: yaw,
                ttl_ms,
                sender,
            },
        )
}

fn posterior() -> impl Strategy<Value = LatentPosterior> {
    (1usize..=8, any::<u32>(), finite()).prop_flat_map(|(dim, used, elbo)| {
        (
            prop::collection::vec(finite(), dim),
            prop::collection::vec(1e-9f64..1e3, dim),
        )
            .prop_map(move |(mean, variance)| LatentPosterior {
                header: Header::default(),
                tick: 3,
                mean,
                variance,
                transitions_used: used,
                elbo,
                steps: 9,
            })
    })
}

proptest! {
    #[test]
    fn arbitrary_bytes_never_panic_any_decoder(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        for topic in ALL_TOPICS {
            let _ = decode_any(topic.suffix, &bytes);
        }
    }

    #[test]
    fn valid_commands_round_trip(command in velocity_command()) {
        let bytes = encode(&command).unwrap();
        prop_assert_eq!(decode::<VelocityCommand>(&bytes).unwrap(), command);
    }

    #[test]
    fn valid_posteriors_round_trip(p in posterior()) {
        let bytes = encode(&p).unwrap();
        prop_assert_eq!(decode::<LatentPosterior>(&bytes).unwrap(), p);
    }

    #[test]
    fn a_corrupted_byte_is_refused_or_still_valid(command in velocity_command(), at in any::<prop::sample::Index>(), value in any::<u8>()) {
        let mut bytes = encode(&command).unwrap();
        let i = at.index(bytes.len());
        bytes[i] = value;
        // Either a clean refusal, or a message that passes every check: never a panic, never
        // a NaN or an out-of-range ttl let through.
        if let Ok(c) = decode::<VelocityCommand>(&bytes) {
            prop_assert!(c.velocity.x_mps.is_finite() && c.velocity.y_mps.is_finite() && c.velocity.z_mps.is_finite());
            prop_assert!((1..=MAX_COMMAND_TTL_MS).contains(&c.ttl_ms));
        }
    }

    #[test]
    fn truncations_of_valid_posteriors_are_refused(p in posterior(), cut in any::<prop::sample::Index>()) {
        let bytes = encode(&p).unwrap();
        let len = cut.index(bytes.len());
        prop_assert!(decode::<LatentPosterior>(&bytes[..len]).is_err());
    }
}
