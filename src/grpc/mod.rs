//! The gRPC side of the service: the `flexstate.v1` contract (proto/flexstate/v1), compiled
//! by build.rs (generated messages, client and server traits, and the descriptor set that
//! server reflection serves), and the `EstimationService.Run` stream: [`run`] (one stream's
//! life), [`frames`] (reading its frames), [`stream`] (the driver of its run's machine),
//! [`convert`] (proto messages to and from the service's types).

pub mod convert;
pub mod frames;
pub mod run;
pub mod stream;

/// Generated from proto/flexstate/v1/estimation.proto (prost + tonic).
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod proto {
    tonic::include_proto!("flexstate.v1");

    /// The encoded `FileDescriptorSet` of the contract (for gRPC server reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/flexstate_descriptor.bin"));
}

#[cfg(test)]
mod tests {
    use super::proto::*;
    use prost::Message;

    #[test]
    fn frames_round_trip_through_the_wire_format() {
        let start = ClientFrame {
            frame: Some(client_frame::Frame::Start(Start {
                robot_id: "flashman".into(),
                robot_revision: 0,
                bank_id: "payload".into(),
                bank_revision: 3,
                sample_rate_hz: 1000.0,
                sensor_layout: vec!["cart".into(), "mid".into(), "tip".into()],
                label: "cell 3".into(),
                reply_every: 1,
                shadow_banks: Vec::new(),
            })),
        };
        let bytes = start.encode_to_vec();
        assert_eq!(ClientFrame::decode(bytes.as_slice()).unwrap(), start);
        let samples = ClientFrame {
            frame: Some(client_frame::Frame::Samples(Samples {
                first_seq: 7,
                samples: vec![Sample {
                    seq: 7,
                    t_ns: 7_000_000,
                    drive_position_m: 0.01,
                    accelerations_m_s2: vec![0.1, -0.2, 0.3],
                    setpoint_m: Some(0.2),
                    joint_angles_rad: vec![0.785],
                }],
            })),
        };
        let bytes = samples.encode_to_vec();
        assert_eq!(ClientFrame::decode(bytes.as_slice()).unwrap(), samples);
        // Garbage is an error, not a panic.
        assert!(ClientFrame::decode(&[0xff, 0xff, 0xff][..]).is_err());
    }

    #[test]
    fn the_descriptor_set_describes_the_run_service() {
        let fds = prost_types::FileDescriptorSet::decode(FILE_DESCRIPTOR_SET).unwrap();
        let file = fds
            .file
            .iter()
            .find(|f| f.package() == "flexstate.v1")
            .expect("flexstate.v1 in the descriptor set");
        let service = &file.service[0];
        assert_eq!(service.name(), "EstimationService");
        let run = &service.method[0];
        assert_eq!(run.name(), "Run");
        assert!(run.client_streaming() && run.server_streaming());
    }
}
