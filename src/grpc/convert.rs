//! The one place proto messages meet the service's types: a `Sample` is a
//! [`WireSample`](crate::service::machine::WireSample) where it was decoded, an `Event`
//! becomes a machine [`Event`], and estimates (the machine's [`Replies`], or stored
//! records after a Resume) become `Estimate` messages.

use super::proto;
use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::service::finalize::Summary;
use crate::service::machine::{Event, EventKind, Replies};
use crate::service::runs::ResumeRun;
use crate::service::setup::StartRun;
use crate::store::codec::{self, EstimateHead};

crate::wire_sample_by_fields!(proto::Sample);

/// A client's event, or INVALID_ARGUMENT when it names no kind.
pub fn event(e: proto::Event, metrics: &Metrics) -> Result<Event, ServiceError> {
    use proto::event::Kind;
    let kind = match e.kind {
        Some(Kind::Pick(p)) => EventKind::Pick { mass_kg: p.mass_kg },
        Some(Kind::Drop(_)) => EventKind::Drop,
        Some(Kind::Marker(m)) => EventKind::Marker { text: m.text },
        None => {
            metrics.reject("bad_event");
            return Err(ServiceError::invalid(
                "event.kind",
                "one of pick, drop or marker is required",
            ));
        }
    };
    Ok(Event { seq: e.seq, kind })
}

/// Appends the machine's estimates to `to` as messages.
pub fn push_replies(replies: &Replies, sensor_ids: &[String], to: &mut Vec<proto::Estimate>) {
    to.extend(
        replies
            .iter()
            .zip(replies.unusable())
            .map(|((head, state, weights), unusable)| {
                estimate(head, state, weights, *unusable, sensor_ids)
            }),
    );
}

/// The wire form of an estimate: `weights` empty when not reported, `unusable` the
/// sensors whose readings the bank could not use (bit k: sensor k of `sensor_ids`).
pub fn estimate(
    h: &EstimateHead,
    state: &[f64],
    weights: &[f64],
    unusable: u64,
    sensor_ids: &[String],
) -> proto::Estimate {
    let f = h.flags;
    proto::Estimate {
        seq: h.seq,
        state: state.to_vec(),
        tip_position_m: h.tip_position_m,
        tip_velocity_m_s: h.tip_velocity_m_s,
        payload_kg: h.payload_kg,
        payload_spread_kg: h.payload_spread_kg,
        weights: weights.to_vec(),
        selected: h.selected,
        command_m: h.command_m,
        flags: Some(proto::EstimateFlags {
            warming_up: f & codec::FLAG_WARMING_UP != 0,
            low_excitation: f & codec::FLAG_LOW_EXCITATION != 0,
            at_grid_edge: f & codec::FLAG_AT_GRID_EDGE != 0,
            excluded_sensor: codec::excluded_sensor(f)
                .and_then(|k| sensor_ids.get(k).cloned())
                .unwrap_or_default(),
            degraded: f & codec::FLAG_DEGRADED != 0,
            time_gap: f & codec::FLAG_TIME_GAP != 0,
            sensor_invalid: f & codec::FLAG_SENSOR_INVALID != 0,
            invalid_sensors: sensors_in(unusable, sensor_ids),
        }),
    }
}

/// The ids of the sensors in `mask` (bit k: `sensor_ids[k]`); allocates only when a bit
/// is set.
pub fn sensors_in(mask: u64, sensor_ids: &[String]) -> Vec<String> {
    if mask == 0 {
        return Vec::new();
    }
    codec::sensors_of(mask, sensor_ids.len())
        .map(|k| sensor_ids[k].clone())
        .collect()
}

/// A server frame.
pub fn frame(f: proto::server_frame::Frame) -> proto::ServerFrame {
    proto::ServerFrame { frame: Some(f) }
}

/// A Start frame as the lifecycle's request (revision 0: the latest).
pub fn start(s: proto::Start) -> StartRun {
    let rev = |r: u64| (r != 0).then_some(r);
    StartRun {
        robot_id: s.robot_id,
        robot_revision: rev(s.robot_revision),
        bank_id: s.bank_id,
        bank_revision: rev(s.bank_revision),
        sample_rate_hz: s.sample_rate_hz,
        sensor_layout: s.sensor_layout,
        label: s.label,
        reply_every: u64::from(s.reply_every),
        shadow_banks: s
            .shadow_banks
            .into_iter()
            .map(|b| (b.bank_id, rev(b.bank_revision)))
            .collect(),
    }
}

/// A Resume frame as the lifecycle's request.
pub fn resume(r: proto::Resume) -> ResumeRun {
    ResumeRun {
        run_id: r.run_id,
        last_acked_seq: r.last_acked_seq,
    }
}

/// A finished run's summary on the wire.
pub fn summary(s: &Summary, run_id: &str) -> proto::RunSummary {
    proto::RunSummary {
        run_id: run_id.to_owned(),
        samples: s.samples,
        duration_s: s.duration_s,
        moves: s.moves,
        final_payload_kg: s.final_payload_kg.unwrap_or(f64::NAN),
        cycle_time_s: s.cycle_time_s,
        residual_vibration_rms_m_s2: s.residual_vibration_rms_m_s2,
        unusable_samples: s.unusable_samples,
    }
}
