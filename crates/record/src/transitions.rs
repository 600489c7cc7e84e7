//! (s_t, a_t, s_{t+1}) from a recording: the planner's own transitions when it published
//! them, otherwise rebuilt at the control rate from what vision saw and what was commanded
//! (a flight flown by a person with `skyhook teleop`, or by any controller).

use skyhook_msgs::codec::decode;
use skyhook_msgs::keys::{CMD_VEL, STATE, TRANSITION};
use skyhook_msgs::{PayloadObservation, Transition, VelocityCommand};

use crate::RecordedMessage;

/// One rebuilt or recorded transition: tick, s_t, a_t, s_{t+1}.
pub type Row = (u64, [f64; 3], [f64; 3], [f64; 3]);

/// What was found and how.
#[derive(Debug, Clone, PartialEq)]
pub struct Extracted {
    pub rows: Vec<Row>,
    /// True when the rows are the planner's published transitions.
    pub from_transitions: bool,
    /// Messages that did not decode (counted, skipped).
    pub undecodable: usize,
}

/// Extracts transitions from the messages of one drone.
///
/// Rebuilding: control ticks fall every `control_period_ns` from the first valid observation
/// (by capture time, the frame stamp's wall clock). At each tick s is the newest valid
/// observation captured less than one period earlier, a the newest command published by then
/// that is still within its time-to-live (no live command: the drone hovers, a = 0). A
/// transition needs s at both ends.
pub fn extract(messages: &[RecordedMessage], control_period_ns: u64) -> Extracted {
    let mut undecodable = 0;
    let transitions: Vec<Transition> = messages
        .iter()
        .filter(|m| m.suffix() == TRANSITION.suffix)
        .filter_map(|m| {
            decode::<Transition>(&m.data)
                .map_err(|_| undecodable += 1)
                .ok()
        })
        .collect();
    if !transitions.is_empty() {
        return Extracted {
            rows: transitions
                .iter()
                .map(|t| {
                    (
                        t.tick,
                        t.state.to_array(),
                        t.action.to_array(),
                        t.next_state.to_array(),
                    )
                })
                .collect(),
            from_transitions: true,
            undecodable,
        };
    }
    let mut observations: Vec<(u64, [f64; 3])> = Vec::new();
    let mut commands: Vec<(u64, u64, [f64; 3])> = Vec::new();
    for m in messages {
        if m.suffix() == STATE.suffix {
            match decode::<PayloadObservation>(&m.data) {
                Ok(o) if o.valid => {
                    observations.push((o.frame_stamp.wall_time_ns, o.state.to_array()))
                }
                Ok(_) => {}
                Err(_) => undecodable += 1,
            }
        } else if m.suffix() == CMD_VEL.suffix {
            match decode::<VelocityCommand>(&m.data) {
                Ok(c) => commands.push((
                    c.header.stamp.wall_time_ns,
                    u64::from(c.ttl_ms) * 1_000_000,
                    c.velocity.to_array(),
                )),
                Err(_) => undecodable += 1,
            }
        }
    }
    observations.sort_by_key(|o| o.0);
    commands.sort_by_key(|c| c.0);
    let mut rows = Vec::new();
    let Some(&(t0, _)) = observations.first() else {
        return Extracted {
            rows,
            from_transitions: false,
            undecodable,
        };
    };
    let t_end = observations.last().map(|o| o.0).unwrap_or(t0);
    let state_at = |t: u64| -> Option<[f64; 3]> {
        let i = observations.partition_point(|o| o.0 <= t);
        let (stamp, s) = *observations.get(i.checked_sub(1)?)?;
        (t - stamp < control_period_ns).then_some(s)
    };
    let action_at = |t: u64| -> [f64; 3] {
        let i = commands.partition_point(|c| c.0 <= t);
        match i.checked_sub(1).map(|j| commands[j]) {
            Some((stamp, ttl, v)) if t - stamp <= ttl => v,
            _ => [0.0; 3],
        }
    };
    let ticks = (t_end - t0) / control_period_ns;
    for k in 0..ticks {
        let t = t0 + k * control_period_ns;
        if let (Some(s), Some(next)) = (state_at(t), state_at(t + control_period_ns)) {
            rows.push((k, s, action_at(t), next));
        }
    }
    Extracted {
        rows,
        from_transitions: false,
        undecodable,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skyhook_msgs::codec::encode;
    use skyhook_msgs::*;

    const PERIOD: u64 = 250_000_000;

    fn observation(t: u64, u: f64) -> RecordedMessage {
        let o = PayloadObservation {
            header: Header::default(),
            tick: 0,
            frame_seq: 0,
            frame_stamp: Stamp {
                wall_time_ns: t,
                sim_time_ns: 0,
            },
            valid: true,
            state: PayloadState {
                u_frac: u,
                v_frac: 0.5,
                area_frac: 1e-3,
            },
            u_px: u * 640.0,
            v_px: 240.0,
            area_px2: 300.0,
            image_width: 640,
            image_height: 480,
        };
        RecordedMessage {
            key: "skyhook/d/state".into(),
            log_time_ns: t,
            publish_time_ns: t,
            data: encode(&o).unwrap(),
        }
    }

    fn command(t: u64, vx: f64, ttl_ms: u32) -> RecordedMessage {
        let c = VelocityCommand {
            header: Header {
                stamp: Stamp {
                    wall_time_ns: t,
                    sim_time_ns: 0,
                },
                ..Header::default()
            },
            tick: 0,
            velocity: Velocity3 {
                x_mps: vx,
                y_mps: 0.0,
                z_mps: 0.0,
            },
            yaw_rate_radps: 0.0,
            ttl_ms,
            sender: "planner/0".to_owned(),
        };
        RecordedMessage {
            key: "skyhook/d/cmd/vel".into(),
            log_time_ns: t,
            publish_time_ns: t,
            data: encode(&c).unwrap(),
        }
    }

    #[test]
    fn a_teleop_flight_is_resampled_at_the_control_rate() {
        // Observations at 30 Hz with u growing 0.01 per frame; a 0.3 m/s command from 0.4 s
        // that lives 500 ms, then nothing.
        let frame_ns = 1_000_000_000 / 30;
        let mut messages: Vec<RecordedMessage> = (0..60)
            .map(|i| observation(1_000 + i * frame_ns, 0.01 * i as f64))
            .collect();
        messages.push(command(1_000 + 400_000_000, 0.3, 500));
        let out = extract(&messages, PERIOD);
        assert!(!out.from_transitions);
        // 60 frames span 1.97 s: ticks 0..7 have a next state.
        assert_eq!(out.rows.len(), 7);
        for (k, s, a, next) in &out.rows {
            let t = 1_000 + k * PERIOD;
            // The newest frame at or before the tick.
            let frame = (t - 1_000) / frame_ns;
            assert!((s[0] - 0.01 * frame as f64).abs() < 1e-12);
            assert!(next[0] > s[0]);
            let live = (1_000 + 400_000_000..=1_000 + 900_000_000).contains(&t);
            assert_eq!(a[0], if live { 0.3 } else { 0.0 }, "tick {k}");
        }
    }

    #[test]
    fn gaps_in_tracking_leave_no_transition_across_them() {
        let mut messages: Vec<RecordedMessage> =
            (0..5).map(|i| observation(i * PERIOD, 0.1)).collect();
        messages.extend((9..12).map(|i| observation(i * PERIOD, 0.2)));
        let out = extract(&messages, PERIOD);
        let ticks: Vec<u64> = out.rows.iter().map(|r| r.0).collect();
        assert_eq!(ticks, vec![0, 1, 2, 3, 9, 10]);
    }
}
