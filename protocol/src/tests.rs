//! Round trips, hostile bytes and per-field validation.

use proptest::prelude::*;

use crate::*;

fn expect() -> Expect {
    Expect {
        agents: Some(2),
        copies: Some(3),
        k: Some(8),
        msg_indices: None,
        actions: Some(5),
        obs_dim: Some(4),
        obs_kind: None,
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
        dones: vec![false, true, true],
        successes: vec![false, true, false],
        truncated: vec![false, false, true],
        final_obs: vec![0, 1, 1, 0],
        dense: Vec::new(),
        final_dense: Vec::new(),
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
        obs_kind: ObsKind::Cells,
        spaces: vec![
            Space {
                obs_dim: 300,
                actions: 5,
                noop_action: 0,
            };
            2
        ],
        max_steps: 16,
        train_steps: 1000,
        comm: Some(CommMode::Cluster),
        k: Some(8),
    });
    roundtrip(&RunInfo {
        env: "closedrooms".into(),
        agents: 2,
        copies: 16,
        obs_kind: ObsKind::Cells,
        spaces: vec![
            Space {
                obs_dim: 300,
                actions: 5,
                noop_action: 0,
            };
            2
        ],
        max_steps: 16,
        train_steps: 1000,
        comm: None,
        k: None,
    });
    roundtrip(&Control::Shutdown {
        reason: "done".into(),
    });
    roundtrip(&Centroids {
        k: 8,
        dim: 2,
        centres: (0..16).map(|i| i as f32 * 0.25 - 1.0).collect(),
    });
}

#[test]
fn centroids_must_match_k_and_dim() {
    let e = Expect {
        k: Some(2),
        latent_dim: Some(2),
        ..Default::default()
    };
    let good = Centroids {
        k: 2,
        dim: 2,
        centres: vec![0.0; 4],
    };
    assert_eq!(decode::<Centroids>(&encode(&good), &e), Ok(good.clone()));
    let short = Centroids {
        centres: vec![0.0; 3],
        ..good.clone()
    };
    assert!(decode::<Centroids>(&encode(&short), &e).is_err());
    let wrong_k = Centroids {
        k: 3,
        centres: vec![0.0; 6],
        ..good.clone()
    };
    assert!(decode::<Centroids>(&encode(&wrong_k), &e).is_err());
    let nan = Centroids {
        centres: vec![0.0, f32::NAN, 0.0, 0.0],
        ..good
    };
    assert!(decode::<Centroids>(&encode(&nan), &e).is_err());
}

#[test]
fn discrete_message_is_step_and_indices_only() {
    // Header (4) + varint step (1) + width code (1) + count (1) + byte length (1) + the
    // indices at 3 bits each: 16 copies of K = 8 fit in 6 bytes.
    let indices: Vec<u8> = (0..16).map(|i| (i % 8) as u8).collect();
    let bytes = encode(&Msg {
        step: 3,
        indices: indices.clone(),
    });
    assert_eq!(bytes.len(), 4 + 1 + 1 + 1 + 1 + 6);
    assert_eq!(bytes[5], 3, "3 bits per index for K = 8");
    let back = decode::<Msg>(&bytes, &Expect::default()).unwrap();
    assert_eq!(back.indices, indices);
}

#[test]
fn packed_indices_round_trip_at_every_width_with_silence() {
    for max in 0..=254u8 {
        for silence in [false, true] {
            let mut v: Vec<u8> = (0..37).map(|i| (i as u8) % (max.max(1))).collect();
            v[5] = max;
            if silence {
                v[0] = SILENCE;
                v[36] = SILENCE;
            }
            let m = Msg {
                step: 1,
                indices: v.clone(),
            };
            let d = decode::<Msg>(&encode(&m), &Expect::default()).unwrap();
            assert_eq!(d.indices, v, "max {max} silence {silence}");
        }
    }
    let all_silent = Msg {
        step: 0,
        indices: vec![SILENCE; 4],
    };
    assert_eq!(
        decode::<Msg>(&encode(&all_silent), &Expect::default()).unwrap(),
        all_silent
    );
    let empty = Msg {
        step: 0,
        indices: vec![],
    };
    assert_eq!(
        decode::<Msg>(&encode(&empty), &Expect::default()).unwrap(),
        empty
    );
}

#[test]
fn multi_index_messages_pack_at_m_times_log2_k_bits_per_copy() {
    // Every (M, K) within the limits: 5 copies of M indices, the largest K − 1, so the
    // width is ⌈log2 K⌉; the packed bytes are ⌈5·M·⌈log2 K⌉ / 8⌉ and decode back.
    let copies = 5;
    for m in 1..=MAX_MSG_INDICES {
        for k in 2..=MAX_K {
            let bits = (usize::BITS - (k - 1).leading_zeros()) as usize;
            assert!(1 << bits >= k && 1 << (bits - 1) < k, "K {k}");
            let mut v: Vec<u8> = (0..copies * m).map(|i| ((i * 7 + 3) % k) as u8).collect();
            v[1] = (k - 1) as u8;
            let msg = Msg {
                step: 2,
                indices: v,
            };
            let bytes = encode(&msg);
            let packed = (copies * m * bits).div_ceil(8);
            // Header 4, step 1, code 1, count 1, byte length 1 (all < 251), the bytes.
            assert_eq!(bytes.len(), 8 + packed, "M {m} K {k}");
            assert_eq!(bytes[5] as usize, bits, "M {m} K {k}");
            let e = Expect {
                copies: Some(copies),
                k: Some(k),
                msg_indices: Some(m),
                ..Expect::default()
            };
            assert_eq!(decode::<Msg>(&bytes, &e).unwrap(), msg, "M {m} K {k}");
        }
    }
}

#[test]
fn a_message_with_another_number_of_indices_per_copy_is_refused() {
    let msg = Msg {
        step: 1,
        indices: vec![1; 6],
    };
    let expect = |m| Expect {
        copies: Some(3),
        msg_indices: m,
        ..Expect::default()
    };
    let bytes = encode(&msg);
    assert!(decode::<Msg>(&bytes, &expect(Some(2))).is_ok());
    assert!(
        decode::<Msg>(&bytes, &expect(None)).is_err(),
        "M = 1 expects 3"
    );
    assert!(decode::<Msg>(&bytes, &expect(Some(4))).is_err());
}

#[test]
fn packed_indices_reject_non_canonical_bytes() {
    let m = Msg {
        step: 1,
        indices: vec![1, 2, 3],
    };
    let good = encode(&m);
    // Layout after the header: step, code, count, byte length, bytes.
    let n = good.len();
    let mut b = good.clone();
    b[n - 1] |= 0x80; // a padding bit set
    assert!(decode::<Msg>(&b, &Expect::default()).is_err());
    let mut b = good.clone();
    b[5] = 9; // width 9
    assert!(decode::<Msg>(&b, &Expect::default()).is_err());
    let mut b = good.clone();
    b[6] = 200; // more indices than the bytes hold
    assert!(decode::<Msg>(&b, &Expect::default()).is_err());
    let mut b = good;
    b[5] |= 0x40; // unknown flag
    assert!(decode::<Msg>(&b, &Expect::default()).is_err());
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
            Kind::Centroids => decode::<Centroids>(&bytes, &e).unwrap_err(),
        }
    };
    // Vector frames: checked like cells, and never mixed with them.
    let dense = || Obs {
        obs: Vec::new(),
        final_obs: Vec::new(),
        dense: vec![0.25; 12],
        final_dense: vec![-1.0; 4],
        ..obs()
    };
    assert_eq!(decode::<Obs>(&encode(&dense()), &e), Ok(dense()));
    let mut o = dense();
    o.dense.pop();
    assert!(matches!(
        bad(encode(&o)),
        DecodeError::BatchLength { field: "obs", .. }
    ));
    let mut o = dense();
    o.final_dense.pop();
    assert!(matches!(
        bad(encode(&o)),
        DecodeError::BatchLength {
            field: "final_obs",
            ..
        }
    ));
    let mut o = dense();
    o.dense[3] = f32::NAN;
    assert_eq!(bad(encode(&o)), DecodeError::NonFinite("dense"));
    let mut o = dense();
    o.final_obs = vec![1; 4];
    assert_eq!(bad(encode(&o)), DecodeError::MixedFrames);
    let cells_run = Expect {
        obs_kind: Some(ObsKind::Cells),
        ..e.clone()
    };
    assert_eq!(
        decode::<Obs>(&encode(&dense()), &cells_run),
        Err(DecodeError::MixedFrames)
    );
    let dense_run = Expect {
        obs_kind: Some(ObsKind::Dense),
        ..e.clone()
    };
    assert_eq!(
        decode::<Obs>(&encode(&obs()), &dense_run),
        Err(DecodeError::MixedFrames)
    );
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
    o.successes.pop();
    assert!(matches!(
        bad(encode(&o)),
        DecodeError::BatchLength {
            field: "successes",
            ..
        }
    ));
    // A success where no episode ended.
    let mut o = obs();
    o.successes[0] = true;
    assert_eq!(bad(encode(&o)), DecodeError::SuccessWithoutDone(0));
    // A truncation where no episode ended, or on a success.
    let mut o = obs();
    o.truncated[0] = true;
    assert_eq!(bad(encode(&o)), DecodeError::TruncatedWithoutDone(0));
    let mut o = obs();
    o.truncated[1] = true;
    assert_eq!(bad(encode(&o)), DecodeError::TruncatedWithoutDone(1));
    let mut o = obs();
    o.truncated.pop();
    assert!(matches!(
        bad(encode(&o)),
        DecodeError::BatchLength {
            field: "truncated",
            ..
        }
    ));
    // One final frame per truncated copy, no more, no less.
    for len in [0, 3, 5, 8] {
        let mut o = obs();
        o.final_obs = vec![0; len];
        assert!(
            matches!(
                bad(encode(&o)),
                DecodeError::BatchLength {
                    field: "final_obs",
                    ..
                }
            ),
            "{len} final cells"
        );
    }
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
        obs_kind: ObsKind::Cells,
        spaces: vec![
            Space {
                obs_dim: 1,
                actions: 5,
                noop_action: 0,
            };
            0
        ],
        max_steps: 1,
        train_steps: 0,
        comm: None,
        k: None,
    };
    assert!(matches!(
        bad(encode(&info)),
        DecodeError::AgentOutOfRange { .. }
    ));
    let space = |noop_action| Space {
        obs_dim: 1,
        actions: 5,
        noop_action,
    };
    let info = RunInfo {
        agents: 2,
        spaces: vec![space(0), space(5)],
        ..info
    };
    assert!(matches!(
        bad(encode(&info)),
        DecodeError::ActionOutOfRange { .. }
    ));
    let ok = RunInfo {
        spaces: vec![space(0); 2],
        ..info.clone()
    };
    // One space per agent, each with an observation.
    assert!(matches!(
        bad(encode(&RunInfo {
            spaces: vec![space(0); 3],
            ..ok.clone()
        })),
        DecodeError::BatchLength {
            field: "spaces",
            ..
        }
    ));
    assert!(matches!(
        bad(encode(&RunInfo {
            spaces: vec![
                Space {
                    obs_dim: 0,
                    ..space(0)
                };
                2
            ],
            ..ok.clone()
        })),
        DecodeError::BatchLength {
            field: "obs_dim",
            ..
        }
    ));
    // A mode that is not one: the name on the wire is checked when it is read.
    let mut unknown = encode(&RunInfo {
        comm: Some(CommMode::Cluster),
        ..ok.clone()
    });
    let at = unknown
        .windows(7)
        .position(|w| w == b"cluster")
        .expect("the mode's name is on the wire");
    unknown[at + 6] = b'X';
    assert!(matches!(bad(unknown), DecodeError::Malformed(m) if m.contains("clusteX")));
    assert!(matches!(
        bad(encode(&RunInfo {
            k: Some(MAX_K as u16 + 1),
            ..ok.clone()
        })),
        DecodeError::TooMany { field: "k", .. }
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
    let _ = decode::<Centroids>(bytes, e);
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
                      dones in proptest::collection::vec(any::<bool>(), 3), wins in proptest::collection::vec(any::<bool>(), 3),
                      missed in any::<bool>(), cuts in proptest::collection::vec(any::<bool>(), 3)) {
        let successes: Vec<bool> = dones.iter().zip(&wins).map(|(&d, &w)| d && w).collect();
        let truncated: Vec<bool> = (0..3).map(|c| dones[c] && !successes[c] && cuts[c]).collect();
        let final_obs = truncated.iter().flat_map(|&t| if t { vec![1, 0, 0, 1] } else { vec![] }).collect();
        let o = Obs { step, phase: Phase::Train, obs: cells, rewards, dones, successes, truncated, final_obs, dense: Vec::new(), final_dense: Vec::new(), missed };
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

// ---------------------------------------------------------------------------------------
// Fuzzing every decoder. `cargo fuzz` needs a nightly toolchain and the network; these
// properties are the offline equivalent: for every payload type, structured random values
// (valid and invalid), mutations of their encodings (flips, truncations, insertions,
// deletions) and random bodies behind the type's own header. Set CLUSTERCOMM_FUZZ_CASES
// (e.g. 1000000) for a long run; the default keeps `cargo test` fast.

/// Cases per fuzz property: `CLUSTERCOMM_FUZZ_CASES`, else 256.
fn fuzz_cases() -> u32 {
    std::env::var("CLUSTERCOMM_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(256)
}

fn fuzz_config() -> ProptestConfig {
    ProptestConfig {
        cases: fuzz_cases(),
        ..ProptestConfig::default()
    }
}

/// One edit of an encoded payload: (what, where, byte).
type Mutation = (u8, usize, u8);

fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    proptest::collection::vec((0u8..4, any::<usize>(), any::<u8>()), 1..5)
}

fn mutate(bytes: &mut Vec<u8>, muts: &[Mutation]) {
    for &(what, pos, byte) in muts {
        match what {
            0 if !bytes.is_empty() => {
                let i = pos % bytes.len();
                bytes[i] = byte;
            }
            1 => bytes.truncate(pos % (bytes.len() + 1)),
            2 => bytes.insert(pos % (bytes.len() + 1), byte),
            3 if !bytes.is_empty() => {
                bytes.remove(pos % bytes.len());
            }
            _ => {}
        }
    }
}

/// A length: mostly the valid one, sometimes anything nearby.
fn len_near(valid: usize) -> impl Strategy<Value = usize> {
    prop_oneof![3 => Just(valid), 1 => 0..valid * 2 + 2]
}

/// A step: mostly within `expect().max_step`, sometimes anything.
fn any_step() -> BoxedStrategy<u64> {
    prop_oneof![4 => 0u64..=1000, 1 => any::<u64>()].boxed()
}

fn any_f32() -> BoxedStrategy<f32> {
    prop_oneof![
        8 => -10.0f32..10.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => any::<f32>(),
    ]
    .boxed()
}

fn vec_of<T: std::fmt::Debug>(
    item: impl Strategy<Value = T> + Clone,
    valid: usize,
) -> impl Strategy<Value = Vec<T>> {
    len_near(valid).prop_flat_map(move |n| proptest::collection::vec(item.clone(), n))
}

fn any_phase() -> impl Strategy<Value = Phase> {
    prop_oneof![Just(Phase::Train), Just(Phase::Eval)]
}

fn any_obs() -> impl Strategy<Value = Obs> {
    (
        any_step(),
        any_phase(),
        vec_of(prop_oneof![0u8..2, any::<u8>()], 12),
        vec_of(any_f32(), 3),
        vec_of(any::<bool>(), 3),
        vec_of(any::<bool>(), 3),
        vec_of(any::<bool>(), 3),
        vec_of(any::<u8>(), 4),
        any::<bool>(),
    )
        .prop_map(
            |(step, phase, obs, rewards, dones, successes, truncated, final_obs, missed)| Obs {
                step,
                phase,
                obs,
                rewards,
                dones,
                successes,
                truncated,
                final_obs,
                dense: Vec::new(),
                final_dense: Vec::new(),
                missed,
            },
        )
}

/// An `Obs` of vector frames, lengths near the valid ones.
fn any_dense_obs() -> impl Strategy<Value = Obs> {
    (any_obs(), vec_of(any_f32(), 12), vec_of(any_f32(), 4)).prop_map(|(o, dense, fin)| Obs {
        obs: Vec::new(),
        final_obs: Vec::new(),
        dense,
        final_dense: fin,
        ..o
    })
}

fn any_act() -> impl Strategy<Value = Act> {
    (
        any_step(),
        vec_of(prop_oneof![4 => 0u8..5, 1 => any::<u8>()], 3),
    )
        .prop_map(|(step, actions)| Act { step, actions })
}

fn any_msg() -> impl Strategy<Value = Msg> {
    (
        any_step(),
        vec_of(
            prop_oneof![4 => 0u8..8, 1 => Just(SILENCE), 1 => any::<u8>()],
            3,
        ),
    )
        .prop_map(|(step, indices)| Msg { step, indices })
}

fn any_latent() -> impl Strategy<Value = Latent> {
    (any_step(), prop_oneof![3 => Just(2u16), 1 => 0u16..5]).prop_flat_map(|(step, dim)| {
        vec_of(any_f32(), 3 * dim as usize).prop_map(move |values| Latent { step, dim, values })
    })
}

fn any_status() -> impl Strategy<Value = Status> {
    (
        prop_oneof![3 => 0u16..2, 1 => any::<u16>()],
        prop_oneof![
            Just(AgentState::Acting),
            Just(AgentState::Updating),
            Just(AgentState::Leaving)
        ],
        any_step(),
    )
        .prop_map(|(agent, state, step)| Status { agent, state, step })
}

fn any_episodes() -> impl Strategy<Value = EpisodeStats> {
    let episode = (
        prop_oneof![3 => 0u32..3, 1 => any::<u32>()],
        vec_of(any_f32(), 2),
        any::<bool>(),
        any::<u32>(),
    )
        .prop_map(|(copy, returns, success, steps)| Episode {
            copy,
            returns,
            success,
            steps,
        });
    (
        any_step(),
        any_phase(),
        proptest::collection::vec(episode, 0..4),
    )
        .prop_map(|(step, phase, episodes)| EpisodeStats {
            step,
            phase,
            episodes,
        })
}

fn any_counters() -> impl Strategy<Value = EnvCounters> {
    (
        any::<[u64; 5]>(),
        vec_of(any::<u64>(), 2),
        vec_of(any::<u64>(), 2),
    )
        .prop_map(
            |(
                [step, env_steps, episodes, malformed, late_actions],
                missed_actions,
                absent_steps,
            )| {
                EnvCounters {
                    step,
                    env_steps,
                    episodes,
                    missed_actions,
                    absent_steps,
                    malformed,
                    late_actions,
                }
            },
        )
}

fn any_train_stats() -> impl Strategy<Value = TrainStats> {
    let value = ("[a-z/_]{0,70}", any::<f64>());
    (
        prop_oneof![3 => 0u16..2, 1 => any::<u16>()],
        any::<u64>(),
        any::<u64>(),
        prop_oneof![
            4 => proptest::collection::vec(value, 0..6),
            1 => proptest::collection::vec(value, 60..70),
        ],
    )
        .prop_map(|(agent, update, global_step, values)| TrainStats {
            agent,
            update,
            global_step,
            values,
        })
}

fn any_run_info() -> impl Strategy<Value = RunInfo> {
    (
        "[a-z]{0,70}",
        prop_oneof![3 => 0u16..70, 1 => any::<u16>()],
        prop_oneof![3 => 0u32..20, 1 => any::<u32>()],
        prop_oneof![3 => 0u32..5000, 1 => any::<u32>()],
        0u16..10,
        0u8..10,
        any::<u32>(),
        any::<u64>(),
        proptest::option::of(proptest::sample::select(CommMode::ALL.to_vec())),
        proptest::option::of(prop_oneof![3 => 0u16..300, 1 => any::<u16>()]),
    )
        .prop_map(
            |(
                env,
                agents,
                copies,
                obs_dim,
                actions,
                noop_action,
                max_steps,
                train_steps,
                comm,
                k,
            )| {
                RunInfo {
                    env,
                    agents,
                    copies,
                    obs_kind: if obs_dim % 2 == 0 {
                        ObsKind::Cells
                    } else {
                        ObsKind::Dense
                    },
                    spaces: vec![
                        Space {
                            obs_dim,
                            actions,
                            noop_action,
                        };
                        (agents as usize).min(70)
                    ],
                    max_steps,
                    train_steps,
                    comm,
                    k,
                }
            },
        )
}

fn any_control() -> impl Strategy<Value = Control> {
    prop_oneof![4 => ".{0,20}", 1 => "x{1020,1030}"].prop_map(|reason| Control::Shutdown { reason })
}

fn any_centroids() -> impl Strategy<Value = Centroids> {
    (
        prop_oneof![3 => Just(8u16), 1 => 0u16..12],
        prop_oneof![3 => Just(2u16), 1 => 0u16..5],
    )
        .prop_flat_map(|(k, dim)| {
            vec_of(any_f32(), k as usize * dim as usize).prop_map(move |centres| Centroids {
                k,
                dim,
                centres,
            })
        })
}

/// The decoder of `T` is exactly "the inverse of encode, then validate": a random value
/// decodes back (bit for bit) iff it is valid, and fails with validate's own error
/// otherwise; a mutated encoding or a random body behind `T`'s header never panics, and
/// whatever it accepts is valid and survives a round trip.
fn check_decoder<T: Payload + std::fmt::Debug>(
    v: &T,
    muts: &[Mutation],
    body: &[u8],
    kind_byte: Option<u8>,
) -> Result<(), TestCaseError> {
    let e = expect();
    let bytes = encode(v);
    match (v.validate(&e), decode::<T>(&bytes, &e)) {
        (Ok(()), Ok(back)) => prop_assert_eq!(encode(&back), bytes.clone()),
        (Err(want), Err(got)) => prop_assert_eq!(want, got),
        (want, got) => prop_assert!(
            false,
            "validate says {:?}, decode says {:?}",
            want,
            got.map(|_| ())
        ),
    }
    let accepted = |b: &[u8]| -> Result<(), TestCaseError> {
        let _ = decode::<T>(b, &Expect::default());
        if let Ok(got) = decode::<T>(b, &e) {
            prop_assert!(got.validate(&e).is_ok(), "accepted an invalid {:?}", got);
            let again = encode(&got);
            prop_assert_eq!(encode(&decode::<T>(&again, &e).expect("re-decodes")), again);
        }
        Ok(())
    };
    let mut m = bytes;
    mutate(&mut m, muts);
    accepted(&m)?;
    let mut g = vec![b'C', b'C', VERSION, kind_byte.unwrap_or(T::KIND as u8)];
    g.extend_from_slice(body);
    accepted(&g)
}

macro_rules! fuzz_decoder {
    ($($name:ident: $t:ty = $strategy:expr;)*) => {
        proptest! {
            #![proptest_config(fuzz_config())]
            $(
                #[test]
                fn $name(
                    v in $strategy,
                    muts in mutations(),
                    body in proptest::collection::vec(any::<u8>(), 0..160),
                    kind in proptest::option::weighted(0.1, any::<u8>()),
                ) {
                    check_decoder::<$t>(&v, &muts, &body, kind)?;
                }
            )*
        }
    };
}

fuzz_decoder! {
    fuzz_decode_obs: Obs = any_obs();
    fuzz_decode_dense_obs: Obs = any_dense_obs();
    fuzz_decode_act: Act = any_act();
    fuzz_decode_msg: Msg = any_msg();
    fuzz_decode_latent: Latent = any_latent();
    fuzz_decode_status: Status = any_status();
    fuzz_decode_episode_stats: EpisodeStats = any_episodes();
    fuzz_decode_env_counters: EnvCounters = any_counters();
    fuzz_decode_train_stats: TrainStats = any_train_stats();
    fuzz_decode_run_info: RunInfo = any_run_info();
    fuzz_decode_control: Control = any_control();
    fuzz_decode_centroids: Centroids = any_centroids();
}
