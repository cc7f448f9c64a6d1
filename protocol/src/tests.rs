//! Round trips, hostile bytes and per-field validation.

use proptest::prelude::*;

use crate::*;

fn expect() -> Expect {
    Expect {
        agents: Some(2),
        copies: Some(3),
        k: Some(8),
        actions: Some(5),
        obs_dim: Some(4),
        latent_dim: Some(2),
        max_step: Some(1000),
    }
}

fn obs() -> Obs {
    Obs {
        step: 7,
        phase: Phase::Train,
        obs: vec![1; 12],
        rewards: vec![0.5, -0.1, 0.0],
        dones: vec![false, true, false],
        missed: false,
    }
}

fn roundtrip<T: Payload + PartialEq + std::fmt::Debug>(p: &T) {
    let bytes = encode(p);
    let back: T = decode(&bytes, &expect()).expect("valid payload decodes");
    assert_eq!(&back, p);
}

#[test]
fn every_type_roundtrips() {
    roundtrip(&obs());
    roundtrip(&Act {
        step: 3,
        actions: vec![0, 4, 2],
    });
    roundtrip(&Msg {
        step: 3,
        indices: vec![0, 7, SILENCE],
    });
    roundtrip(&Latent {
        step: 3,
        dim: 2,
        values: vec![0.1; 6],
    });
    roundtrip(&Status {
        agent: 1,
        state: AgentState::Updating,
        step: 9,
    });
    roundtrip(&EpisodeStats {
        step: 9,
        phase: Phase::Eval,
        episodes: vec![Episode {
            copy: 2,
            returns: vec![0.5, 0.25],
            success: true,
            steps: 4,
        }],
    });
    roundtrip(&EnvCounters {
        step: 1,
        env_steps: 3,
        episodes: 0,
        missed_actions: vec![0, 1],
        absent_steps: vec![0, 0],
        malformed: 2,
        late_actions: 0,
    });
    roundtrip(&TrainStats {
        agent: 0,
        update: 1,
        global_step: 128,
        values: vec![("losses/value_loss".into(), 0.5)],
    });
    roundtrip(&RunInfo {
        env: "closedrooms".into(),
        agents: 2,
        copies: 16,
        obs_dim: 300,
        actions: 5,
        noop_action: 0,
        max_steps: 16,
        train_steps: 1000,
    });
    roundtrip(&Control::Shutdown {
        reason: "done".into(),
    });
}

#[test]
fn discrete_message_is_step_and_indices_only() {
    // Header (4) + varint step (1) + varint length (1) + one byte per copy.
    let bytes = encode(&Msg {
        step: 3,
        indices: vec![1, 2, 3],
    });
    assert_eq!(bytes.len(), 4 + 1 + 1 + 3);
}

#[test]
fn header_errors() {
    let good = encode(&obs());
    assert_eq!(
        decode::<Obs>(&good[..2], &expect()),
        Err(DecodeError::TooShort(2))
    );
    let mut b = good.clone();
    b[0] = b'X';
    assert_eq!(decode::<Obs>(&b, &expect()), Err(DecodeError::BadMagic));
    let mut b = good.clone();
    b[2] = 99;
    assert_eq!(
        decode::<Obs>(&b, &expect()),
        Err(DecodeError::UnknownVersion(99))
    );
    let mut b = good.clone();
    b[3] = 200;
    assert_eq!(
        decode::<Obs>(&b, &expect()),
        Err(DecodeError::UnknownKind(200))
    );
    assert!(matches!(
        decode::<Act>(&good, &expect()),
        Err(DecodeError::WrongKind {
            expected: Kind::Act,
            got: Kind::Obs
        })
    ));
    let big = vec![0u8; MAX_PAYLOAD + 1];
    assert!(matches!(
        decode::<Obs>(&big, &expect()),
        Err(DecodeError::Oversized { .. })
    ));
}

#[test]
fn truncated_and_trailing_bodies_are_malformed() {
    let good = encode(&obs());
    assert!(matches!(
        decode::<Obs>(&good[..good.len() - 1], &expect()),
        Err(DecodeError::Malformed(_))
    ));
    let mut long = good.clone();
    long.push(0);
    assert!(matches!(
        decode::<Obs>(&long, &expect()),
        Err(DecodeError::Malformed(_))
    ));
}

#[test]
fn each_invalid_field_is_rejected() {
    let e = expect();
    let bad = |bytes: Vec<u8>| -> DecodeError {
        let h = decode_header(&bytes).unwrap();
        match h.kind {
            Kind::Obs => decode::<Obs>(&bytes, &e).unwrap_err(),
            Kind::Act => decode::<Act>(&bytes, &e).unwrap_err(),
            Kind::Msg => decode::<Msg>(&bytes, &e).unwrap_err(),
            Kind::Latent => decode::<Latent>(&bytes, &e).unwrap_err(),
            Kind::Status => decode::<Status>(&bytes, &e).unwrap_err(),
            Kind::Episodes => decode::<EpisodeStats>(&bytes, &e).unwrap_err(),
            Kind::EnvCounters => decode::<EnvCounters>(&bytes, &e).unwrap_err(),
            Kind::TrainStats => decode::<TrainStats>(&bytes, &e).unwrap_err(),
            Kind::Control => decode::<Control>(&bytes, &e).unwrap_err(),
            Kind::RunInfo => decode::<RunInfo>(&bytes, &e).unwrap_err(),
        }
    };
    // Batch lengths.
    let mut o = obs();
    o.obs.pop();
    assert!(matches!(
        bad(encode(&o)),
        DecodeError::BatchLength { field: "obs", .. }
    ));
    let mut o = obs();
    o.dones.push(true);
    assert!(matches!(
        bad(encode(&o)),
        DecodeError::BatchLength { field: "dones", .. }
    ));
    let mut o = obs();
    o.rewards[0] = f32::NAN;
    assert_eq!(bad(encode(&o)), DecodeError::NonFinite("rewards"));
    let mut o = obs();
    o.step = 1001;
    assert!(matches!(
        bad(encode(&o)),
        DecodeError::StepOutOfRange { step: 1001, .. }
    ));
    // Actions.
    assert_eq!(
        bad(encode(&Act {
            step: 1,
            actions: vec![0, 5, 0]
        })),
        DecodeError::ActionOutOfRange {
            action: 5,
            actions: 5
        }
    );
    assert!(matches!(
        bad(encode(&Act {
            step: 1,
            actions: vec![0, 1]
        })),
        DecodeError::BatchLength {
            field: "actions",
            expected: 3,
            got: 2
        }
    ));
    // Messages: index >= K, wrong batch length.
    assert_eq!(
        bad(encode(&Msg {
            step: 1,
            indices: vec![0, 8, 1]
        })),
        DecodeError::IndexOutOfRange { index: 8, k: 8 }
    );
    assert!(matches!(
        bad(encode(&Msg {
            step: 1,
            indices: vec![0; 4]
        })),
        DecodeError::BatchLength { .. }
    ));
    // Latent: wrong dim, wrong length, NaN.
    assert!(matches!(
        bad(encode(&Latent {
            step: 1,
            dim: 3,
            values: vec![0.0; 9]
        })),
        DecodeError::BatchLength { field: "dim", .. }
    ));
    assert!(matches!(
        bad(encode(&Latent {
            step: 1,
            dim: 2,
            values: vec![0.0; 5]
        })),
        DecodeError::BatchLength {
            field: "values",
            ..
        }
    ));
    assert_eq!(
        bad(encode(&Latent {
            step: 1,
            dim: 2,
            values: vec![f32::INFINITY; 6]
        })),
        DecodeError::NonFinite("values")
    );
    // Agent ids.
    assert_eq!(
        bad(encode(&Status {
            agent: 2,
            state: AgentState::Acting,
            step: 0
        })),
        DecodeError::AgentOutOfRange {
            agent: 2,
            agents: 2
        }
    );
    assert!(matches!(
        bad(encode(&TrainStats {
            agent: 5,
            update: 0,
            global_step: 0,
            values: vec![]
        })),
        DecodeError::AgentOutOfRange { .. }
    ));
    assert!(matches!(
        bad(encode(&TrainStats {
            agent: 0,
            update: 0,
            global_step: 0,
            values: vec![("x".repeat(65), 0.0)]
        })),
        DecodeError::TooMany { .. }
    ));
    // Episodes: copy out of range, returns of the wrong length.
    let ep = |copy, n| EpisodeStats {
        step: 0,
        phase: Phase::Train,
        episodes: vec![Episode {
            copy,
            returns: vec![0.0; n],
            success: false,
            steps: 1,
        }],
    };
    assert!(matches!(
        bad(encode(&ep(3, 2))),
        DecodeError::BatchLength { field: "copy", .. }
    ));
    assert!(matches!(
        bad(encode(&ep(0, 3))),
        DecodeError::BatchLength {
            field: "returns",
            ..
        }
    ));
    let info = RunInfo {
        env: "x".into(),
        agents: 0,
        copies: 1,
        obs_dim: 1,
        actions: 5,
        noop_action: 0,
        max_steps: 1,
        train_steps: 0,
    };
    assert!(matches!(
        bad(encode(&info)),
        DecodeError::AgentOutOfRange { .. }
    ));
    let info = RunInfo {
        agents: 2,
        noop_action: 5,
        ..info
    };
    assert!(matches!(
        bad(encode(&info)),
        DecodeError::ActionOutOfRange { .. }
    ));
    assert!(matches!(
        bad(encode(&EnvCounters {
            missed_actions: vec![0; 3],
            absent_steps: vec![0; 2],
            ..Default::default()
        })),
        DecodeError::BatchLength { .. }
    ));
}

#[test]
fn huge_length_prefix_does_not_allocate_or_panic() {
    // A Msg body claiming 2^60 indices.
    let mut b = vec![b'C', b'C', VERSION, Kind::Msg as u8, 1];
    b.extend_from_slice(&[0xff, 0, 0, 0, 0, 0, 0, 0, 0x10]);
    assert!(decode::<Msg>(&b, &Expect::default()).is_err());
}

fn decode_any(bytes: &[u8], e: &Expect) {
    let _ = decode::<Obs>(bytes, e);
    let _ = decode::<Act>(bytes, e);
    let _ = decode::<Msg>(bytes, e);
    let _ = decode::<Latent>(bytes, e);
    let _ = decode::<Status>(bytes, e);
    let _ = decode::<EpisodeStats>(bytes, e);
    let _ = decode::<EnvCounters>(bytes, e);
    let _ = decode::<TrainStats>(bytes, e);
    let _ = decode::<Control>(bytes, e);
    let _ = decode::<RunInfo>(bytes, e);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        decode_any(&bytes, &expect());
        decode_any(&bytes, &Expect::default());
    }

    #[test]
    fn arbitrary_bodies_behind_valid_headers_never_panic(
        kind in 1u8..=10,
        body in proptest::collection::vec(any::<u8>(), 0..128),
    ) {
        let mut bytes = vec![b'C', b'C', VERSION, kind];
        bytes.extend_from_slice(&body);
        decode_any(&bytes, &expect());
    }

    #[test]
    fn msg_roundtrips(step in 0u64..1000, indices in proptest::collection::vec(prop_oneof![0u8..8, Just(SILENCE)], 3)) {
        let m = Msg { step, indices };
        prop_assert_eq!(decode::<Msg>(&encode(&m), &expect()).unwrap(), m);
    }

    #[test]
    fn obs_roundtrips(step in 0u64..1000, cells in proptest::collection::vec(0u8..2, 12),
                      rewards in proptest::collection::vec(-1.0f32..1.0, 3),
                      dones in proptest::collection::vec(any::<bool>(), 3), missed in any::<bool>()) {
        let o = Obs { step, phase: Phase::Train, obs: cells, rewards, dones, missed };
        prop_assert_eq!(decode::<Obs>(&encode(&o), &expect()).unwrap(), o);
    }

    #[test]
    fn act_roundtrips(step in 0u64..1000, actions in proptest::collection::vec(0u8..5, 3)) {
        let a = Act { step, actions };
        prop_assert_eq!(decode::<Act>(&encode(&a), &expect()).unwrap(), a);
    }

    #[test]
    fn latent_roundtrips(step in 0u64..1000, values in proptest::collection::vec(-10.0f32..10.0, 6)) {
        let l = Latent { step, dim: 2, values };
        prop_assert_eq!(decode::<Latent>(&encode(&l), &expect()).unwrap(), l);
    }

    #[test]
    fn flipped_bytes_never_panic(idx in 0usize..64, val in any::<u8>()) {
        let mut b = encode(&obs());
        let i = idx % b.len();
        b[i] = val;
        decode_any(&b, &expect());
    }
}
