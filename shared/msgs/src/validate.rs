//! The checks a receiver runs before it trusts a payload: protocol version, lengths
//! within capacity, finite numbers, known flags.

use crate::{
    Ack, EpisodeSummary, FixedVec, Header, MAX_MODEL_BYTES, MAX_STAGES, MODEL_KIND_LWR,
    MODEL_KIND_NN, ModelUpdate, NUM_STRATEGIES, PLAN_FLAG_EXPLORE, PLAN_FLAG_LOCK_STEP,
    PLAN_RESP_EXPLORATORY, PLAN_RESP_INVALID_REQUEST, PLAN_RESP_REPLAYED, PLAN_RESP_TIMED_OUT,
    PROTOCOL_VERSION, PlanRequest, PlanResponse, StageState, Transition,
};

/// Why a payload was rejected. Each variant names the offending field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ValidationError {
    /// `header.protocol` is not this build's [`PROTOCOL_VERSION`].
    #[error("protocol version {got}, expected {expected}")]
    Protocol {
        /// The version the payload carries.
        got: u32,
        /// [`PROTOCOL_VERSION`].
        expected: u32,
    },
    /// A length or index is beyond what the field can hold.
    #[error("{field}: length {len} exceeds capacity {capacity}")]
    Length {
        /// The offending field, e.g. `"action"` or `"header.stage"`.
        field: &'static str,
        /// The length (or index) the payload carries.
        len: usize,
        /// The largest value allowed.
        capacity: usize,
    },
    /// A number is NaN or infinite.
    #[error("{field}[{index}] is not finite ({value})")]
    NotFinite {
        /// The offending field (or group of fields).
        field: &'static str,
        /// Position of the first non-finite entry in the field.
        index: usize,
        /// That entry.
        value: f64,
    },
    /// Any other inconsistency: unknown flag bits or model kind, a stage beyond the
    /// chain, a payload that does not match its header.
    #[error("{field}: {why}")]
    Invalid {
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        why: String,
    },
}

/// A payload type of the contract.
pub trait Message: Copy + std::fmt::Debug + Default + Send + 'static {
    /// Short name for logs and errors.
    const NAME: &'static str;
    /// The common header.
    fn header(&self) -> &Header;
    /// Mutable header (the bus stamps seq and source).
    fn header_mut(&mut self) -> &mut Header;
    /// Checks everything a peer could have got wrong.
    fn validate(&self) -> Result<(), ValidationError>;
}

fn check_header(h: &Header) -> Result<(), ValidationError> {
    if h.protocol != PROTOCOL_VERSION {
        return Err(ValidationError::Protocol {
            got: h.protocol,
            expected: PROTOCOL_VERSION,
        });
    }
    if h.stage as usize > MAX_STAGES {
        return Err(ValidationError::Length {
            field: "header.stage",
            len: h.stage as usize,
            capacity: MAX_STAGES,
        });
    }
    check_finite("header.sim_time", &[h.sim_time])
}

/// A strategy number and a bit set of strategies that name strategies there are.
fn check_strategy(strategy: u8, branches: u8) -> Result<(), ValidationError> {
    if strategy as usize >= NUM_STRATEGIES {
        return Err(ValidationError::Invalid {
            field: "strategy",
            why: format!("{strategy} (at most {} strategies)", NUM_STRATEGIES),
        });
    }
    check_flags("branches_planned", branches, (1 << NUM_STRATEGIES) - 1)
}

fn check_finite(field: &'static str, values: &[f64]) -> Result<(), ValidationError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ValidationError::NotFinite {
            field,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

fn check_vec<const N: usize>(field: &'static str, v: &FixedVec<N>) -> Result<(), ValidationError> {
    if v.len as usize > N {
        return Err(ValidationError::Length {
            field,
            len: v.len as usize,
            capacity: N,
        });
    }
    check_finite(field, v.as_slice())
}

fn check_flags(field: &'static str, flags: u8, known: u8) -> Result<(), ValidationError> {
    if flags & !known != 0 {
        return Err(ValidationError::Invalid {
            field,
            why: format!("unknown bits {:#04x}", flags & !known),
        });
    }
    Ok(())
}

fn check_stage_count(field: &'static str, n: u32) -> Result<(), ValidationError> {
    if n as usize > MAX_STAGES {
        return Err(ValidationError::Length {
            field,
            len: n as usize,
            capacity: MAX_STAGES,
        });
    }
    Ok(())
}

macro_rules! header_access {
    () => {
        fn header(&self) -> &Header {
            &self.header
        }
        fn header_mut(&mut self) -> &mut Header {
            &mut self.header
        }
    };
}

impl Message for StageState {
    const NAME: &'static str = "StageState";
    header_access!();
    fn validate(&self) -> Result<(), ValidationError> {
        check_header(&self.header)?;
        check_vec("state", &self.state)
    }
}

impl Message for Transition {
    const NAME: &'static str = "Transition";
    header_access!();
    fn validate(&self) -> Result<(), ValidationError> {
        check_header(&self.header)?;
        check_vec("state", &self.state)?;
        check_vec("action", &self.action)?;
        check_vec("next_state", &self.next_state)?;
        if self.header.stage as usize >= MAX_STAGES {
            return Err(ValidationError::Length {
                field: "header.stage",
                len: self.header.stage as usize,
                capacity: MAX_STAGES - 1,
            });
        }
        Ok(())
    }
}

impl Message for PlanRequest {
    const NAME: &'static str = "PlanRequest";
    header_access!();
    fn validate(&self) -> Result<(), ValidationError> {
        check_header(&self.header)?;
        check_vec("state", &self.state)?;
        check_stage_count("num_stages", self.num_stages)?;
        if self.header.stage >= self.num_stages {
            return Err(ValidationError::Invalid {
                field: "header.stage",
                why: format!(
                    "stage {} is not below num_stages {}",
                    self.header.stage, self.num_stages
                ),
            });
        }
        check_flags("flags", self.flags, PLAN_FLAG_LOCK_STEP | PLAN_FLAG_EXPLORE)?;
        check_flags("strategies", self.strategies, (1 << NUM_STRATEGIES) - 1)?;
        check_vec("initial_state", &self.initial_state)?;
        check_vec("reward_params", &self.reward_params)
    }
}

impl Message for PlanResponse {
    const NAME: &'static str = "PlanResponse";
    header_access!();
    fn validate(&self) -> Result<(), ValidationError> {
        check_header(&self.header)?;
        check_stage_count("num_stages", self.num_stages)?;
        if self.first_stage > self.num_stages {
            return Err(ValidationError::Invalid {
                field: "first_stage",
                why: format!(
                    "{} is beyond num_stages {}",
                    self.first_stage, self.num_stages
                ),
            });
        }
        for a in &self.actions {
            check_vec("actions", a)?;
        }
        check_finite("expected_return", &[self.expected_return])?;
        check_finite("return_std", &[self.return_std])?;
        check_finite("planned_return", &[self.planned_return])?;
        check_finite("branch_returns", &self.branch_returns)?;
        check_strategy(self.strategy, self.branches_planned)?;
        check_flags(
            "flags",
            self.flags,
            PLAN_RESP_EXPLORATORY
                | PLAN_RESP_TIMED_OUT
                | PLAN_RESP_INVALID_REQUEST
                | PLAN_RESP_REPLAYED,
        )
    }
}

impl Message for ModelUpdate {
    const NAME: &'static str = "ModelUpdate";
    header_access!();
    fn validate(&self) -> Result<(), ValidationError> {
        check_header(&self.header)?;
        if self.kind != MODEL_KIND_NN && self.kind != MODEL_KIND_LWR {
            return Err(ValidationError::Invalid {
                field: "kind",
                why: format!("unknown model kind {}", self.kind),
            });
        }
        if self.payload_len as usize > MAX_MODEL_BYTES {
            return Err(ValidationError::Length {
                field: "payload_len",
                len: self.payload_len as usize,
                capacity: MAX_MODEL_BYTES,
            });
        }
        Ok(())
    }
}

impl ModelUpdate {
    /// Checks the header and that `payload` is the one it describes.
    pub fn validate_payload(&self, payload: &[u8]) -> Result<(), ValidationError> {
        self.validate()?;
        if payload.len() as u64 != self.payload_len {
            return Err(ValidationError::Invalid {
                field: "payload_len",
                why: format!(
                    "header says {} bytes, payload has {}",
                    self.payload_len,
                    payload.len()
                ),
            });
        }
        let crc = crc32(payload);
        if crc != self.checksum {
            return Err(ValidationError::Invalid {
                field: "checksum",
                why: format!(
                    "payload crc {crc:#010x} differs from header {:#010x}",
                    self.checksum
                ),
            });
        }
        Ok(())
    }
}

/// CRC-32 (IEEE 802.3) of `bytes`, as the model-update header carries it.
pub fn crc32(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

impl Message for Ack {
    const NAME: &'static str = "Ack";
    header_access!();
    fn validate(&self) -> Result<(), ValidationError> {
        check_header(&self.header)?;
        for s in &self.sources {
            if s.used > 1 {
                return Err(ValidationError::Invalid {
                    field: "sources.used",
                    why: format!("flag byte {}", s.used),
                });
            }
            if s.last_stage as usize >= crate::MAX_STAGES {
                return Err(ValidationError::Invalid {
                    field: "sources.last_stage",
                    why: format!("{} (at most {} stages)", s.last_stage, crate::MAX_STAGES),
                });
            }
            let end = s
                .last_rejected_reason
                .iter()
                .position(|&b| b == 0)
                .unwrap_or(s.last_rejected_reason.len());
            if std::str::from_utf8(&s.last_rejected_reason[..end]).is_err() {
                return Err(ValidationError::Invalid {
                    field: "sources.last_rejected_reason",
                    why: "not UTF-8".into(),
                });
            }
        }
        Ok(())
    }
}

impl Message for EpisodeSummary {
    const NAME: &'static str = "EpisodeSummary";
    header_access!();
    fn validate(&self) -> Result<(), ValidationError> {
        check_header(&self.header)?;
        check_finite(
            "episode values",
            &[
                self.episode_return,
                self.poured,
                self.spilled,
                self.duration,
                self.wall_time,
                self.predicted_return,
                self.planned_return,
                self.branch_returns[0],
                self.branch_returns[1],
            ],
        )?;
        check_strategy(self.strategy, self.branches_planned)?;
        for (field, flag) in [
            ("particles_conserved", self.particles_conserved),
            ("aborted", self.aborted),
            ("replayed", self.replayed),
        ] {
            if flag > 1 {
                return Err(ValidationError::Invalid {
                    field,
                    why: format!("flag byte {flag}"),
                });
            }
        }
        for a in &self.actions {
            check_vec("actions", a)?;
        }
        check_vec("initial_state", &self.initial_state)?;
        check_vec("reward_params", &self.reward_params)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ActionVec, StateVec};
    use crate::{STRATEGY_SHAKE, STRATEGY_TIP};

    fn transition() -> Transition {
        Transition {
            header: Header::new(1, 7, 2, 1, 0.5),
            state: StateVec::from_slice(&[0.1, 0.2, 0.3]).expect("fits"),
            action: ActionVec::from_slice(&[0.4, 0.5]).expect("fits"),
            next_state: StateVec::from_slice(&[1.0; 5]).expect("fits"),
        }
    }

    #[test]
    fn a_good_transition_passes() {
        assert_eq!(transition().validate(), Ok(()));
    }

    #[test]
    fn wrong_protocol_is_rejected() {
        let mut t = transition();
        t.header.protocol = PROTOCOL_VERSION + 1;
        assert!(matches!(
            t.validate(),
            Err(ValidationError::Protocol { got, .. }) if got == PROTOCOL_VERSION + 1
        ));
    }

    #[test]
    fn length_over_capacity_is_rejected_and_named() {
        let mut t = transition();
        t.action.len = 9;
        let err = t.validate().expect_err("over capacity");
        assert!(matches!(
            err,
            ValidationError::Length {
                field: "action",
                len: 9,
                ..
            }
        ));
        assert!(err.to_string().contains("action"));
        // as_slice never panics on a bad length
        assert_eq!(t.action.as_slice().len(), 8);
    }

    #[test]
    fn non_finite_is_rejected_with_index() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut t = transition();
            t.next_state.data[3] = bad;
            assert!(matches!(
                t.validate(),
                Err(ValidationError::NotFinite {
                    field: "next_state",
                    index: 3,
                    ..
                })
            ));
        }
        // NaN beyond len is not looked at: it is not part of the vector
        let mut t = transition();
        t.next_state.data[20] = f64::NAN;
        assert_eq!(t.validate(), Ok(()));
    }

    #[test]
    fn plan_request_checks_stage_and_flags() {
        let mut r = PlanRequest {
            header: Header::new(0, 1, 0, 0, 0.0),
            num_stages: 4,
            flags: PLAN_FLAG_LOCK_STEP,
            ..Default::default()
        };
        assert_eq!(r.validate(), Ok(()));
        r.header.stage = 4;
        assert!(r.validate().is_err());
        r.header.stage = 0;
        r.flags = 0x80;
        assert!(matches!(
            r.validate(),
            Err(ValidationError::Invalid { field: "flags", .. })
        ));
        r.flags = 0;
        r.strategies = 1 << STRATEGY_TIP | 1 << STRATEGY_SHAKE;
        assert_eq!(r.validate(), Ok(()));
        r.strategies = 1 << NUM_STRATEGIES;
        assert!(matches!(
            r.validate(),
            Err(ValidationError::Invalid {
                field: "strategies",
                ..
            })
        ));
    }

    #[test]
    fn plan_responses_and_summaries_name_a_strategy_there_is_with_finite_branch_returns() {
        let req = PlanRequest {
            num_stages: 4,
            ..Default::default()
        };
        let mut r = PlanResponse::answering(&req, 5);
        r.header.protocol = crate::PROTOCOL_VERSION;
        r.strategy = STRATEGY_SHAKE;
        r.branches_planned = 0b11;
        r.branch_returns = [-0.2, -0.1];
        assert_eq!(r.validate(), Ok(()));
        r.strategy = 2;
        assert!(matches!(
            r.validate(),
            Err(ValidationError::Invalid {
                field: "strategy",
                ..
            })
        ));
        r.strategy = STRATEGY_TIP;
        r.branch_returns[1] = f64::NAN;
        assert!(matches!(
            r.validate(),
            Err(ValidationError::NotFinite {
                field: "branch_returns",
                index: 1,
                ..
            })
        ));
        let mut s = EpisodeSummary {
            header: Header::new(0, 1, 0, 0, 0.0),
            strategy: STRATEGY_SHAKE,
            branches_planned: 0b10,
            ..Default::default()
        };
        assert_eq!(s.validate(), Ok(()));
        s.branches_planned = 0b100;
        assert!(s.validate().is_err());
    }

    #[test]
    fn model_update_checks_payload_length_and_crc() {
        let payload = b"some model bytes".to_vec();
        let mut m = ModelUpdate {
            header: Header::default(),
            version: 3,
            kind: MODEL_KIND_NN,
            input_dim: 3,
            output_dim: 5,
            checksum: crc32(&payload),
            payload_len: payload.len() as u64,
        };
        assert_eq!(m.validate_payload(&payload), Ok(()));
        let mut flipped = payload.clone();
        flipped[2] ^= 0x10;
        assert!(matches!(
            m.validate_payload(&flipped),
            Err(ValidationError::Invalid {
                field: "checksum",
                ..
            })
        ));
        assert!(m.validate_payload(&payload[..4]).is_err());
        m.kind = 77;
        assert!(m.validate_payload(&payload).is_err());
    }

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }
}
