//! Payloads as bytes, for links that leave shared memory (the Zenoh tunnel): a payload
//! travels as its in-memory layout and is checked again on the way in.
//!
//! Every payload is `repr(C)` plain data without padding (each gap is a named `reserved`
//! field; the tests below check it) and with only integer and float fields, so every
//! byte pattern of the right length is a value, and [`Message::validate`] decides
//! whether it is a good one. Both ends must share the byte order (the protocol version
//! check refuses the other one).

use crate::{Ack, EpisodeSummary, Message, ModelUpdate, PlanRequest, PlanResponse};
use crate::{StageState, Transition, ValidationError};

/// A payload type that may travel as bytes: plain data, no padding, every bit pattern a
/// value (sealed: only the contract's payloads).
pub trait Wire: Message + sealed::Sealed {}

mod sealed {
    pub trait Sealed {}
}

macro_rules! wire {
    ($($t:ty),*) => {$(
        impl sealed::Sealed for $t {}
        impl Wire for $t {}
    )*};
}
wire!(
    StageState,
    Transition,
    PlanRequest,
    PlanResponse,
    ModelUpdate,
    Ack,
    EpisodeSummary
);

/// The bytes of `msg` (its in-memory layout).
pub fn to_bytes<T: Wire>(msg: &T) -> Vec<u8> {
    let len = std::mem::size_of::<T>();
    // SAFETY: `T: Wire` is plain `repr(C)` data without padding, so all `len` bytes
    // behind the reference are initialised.
    let bytes = unsafe { std::slice::from_raw_parts((msg as *const T).cast::<u8>(), len) };
    bytes.to_vec()
}

/// The payload in `bytes`, checked: the length must be the type's, and the value must
/// pass [`Message::validate`].
pub fn from_bytes<T: Wire>(bytes: &[u8]) -> Result<T, ValidationError> {
    let len = std::mem::size_of::<T>();
    if bytes.len() != len {
        return Err(ValidationError::Invalid {
            field: "payload",
            why: format!("{} bytes, a {} has {len}", bytes.len(), T::NAME),
        });
    }
    // SAFETY: the length is the type's, `read_unaligned` needs no alignment, and every
    // byte pattern is a value of a `Wire` type (integers and floats only).
    let msg = unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) };
    msg.validate()?;
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FixedVec, Header, SourceAck};

    /// The fields' sizes add up to the type's: no padding (a field left out of the
    /// list makes the sum smaller and the check fail).
    macro_rules! assert_no_padding {
        ($t:ty { $($f:ident),* $(,)? }) => {{
            let v = <$t>::default();
            let sum = 0 $(+ std::mem::size_of_val(&v.$f))*;
            assert_eq!(sum, std::mem::size_of::<$t>(), "{} has padding", stringify!($t));
        }};
    }

    #[test]
    fn no_payload_has_padding() {
        assert_no_padding!(Header {
            protocol,
            stage,
            seq,
            episode,
            sim_time,
            source,
            reserved
        });
        assert_no_padding!(FixedVec<3> { len, reserved, data });
        assert_no_padding!(StageState { header, state });
        assert_no_padding!(Transition {
            header,
            state,
            action,
            next_state
        });
        assert_no_padding!(PlanRequest {
            header,
            state,
            num_stages,
            flags,
            strategies,
            reserved,
            samples_sent,
            reward_params,
            deadline_ms,
            seed,
            initial_state
        });
        assert_no_padding!(crate::PlannerStats {
            starts,
            iterations,
            evaluations,
            plan_time_us,
            wait_time_us
        });
        assert_no_padding!(PlanResponse {
            header,
            first_stage,
            num_stages,
            actions,
            expected_return,
            return_std,
            planned_return,
            flags,
            exploratory_stages,
            strategy,
            branches_planned,
            reserved,
            model_versions,
            stats,
            branch_returns
        });
        assert_no_padding!(ModelUpdate {
            header,
            version,
            kind,
            input_dim,
            output_dim,
            checksum,
            payload_len
        });
        assert_no_padding!(SourceAck {
            source,
            used,
            reserved,
            durable_seq,
            stored,
            stored_per_stage,
            last_episode,
            last_stage,
            reserved2,
            rejected,
            last_rejected_seq,
            last_rejected_reason
        });
        assert_no_padding!(Ack { header, sources });
        assert_no_padding!(EpisodeSummary {
            header,
            episode_return,
            poured,
            spilled,
            duration,
            wall_time,
            particles_conserved,
            exploratory_stages,
            aborted,
            replayed,
            strategy,
            branches_planned,
            reserved,
            actions,
            predicted_return,
            planned_return,
            plan_time_us,
            model_versions,
            reward_params,
            initial_state,
            branch_returns
        });
    }

    fn transition() -> Transition {
        let mut t = Transition {
            header: Header::new(2, 17, 5, 1, 0.25),
            ..Default::default()
        };
        t.state = FixedVec::from_slice(&[0.1, -0.2, 0.3]).expect("fits");
        t.action = FixedVec::from_slice(&[0.5, 0.6]).expect("fits");
        t.next_state = FixedVec::from_slice(&[1.0, 2.0, 3.0, 4.0]).expect("fits");
        t
    }

    #[test]
    fn a_payload_comes_back_equal() {
        let t = transition();
        let back: Transition = from_bytes(&to_bytes(&t)).expect("valid");
        assert_eq!(back, t);
        let mut ack = Ack::default();
        ack.sources[0] = SourceAck {
            source: 1,
            used: 1,
            durable_seq: 9,
            ..Default::default()
        };
        ack.sources[0].set_rejected_reason("state[0] is not finite");
        let back: Ack = from_bytes(&to_bytes(&ack)).expect("valid");
        assert_eq!(back, ack);
        assert_eq!(back.sources[0].rejected_reason(), "state[0] is not finite");
    }

    #[test]
    fn wrong_lengths_and_bad_values_are_refused_by_name() {
        let bytes = to_bytes(&transition());
        let e = from_bytes::<Transition>(&bytes[..bytes.len() - 1]).expect_err("short");
        assert!(e.to_string().contains("a Transition has"), "{e}");
        let e = from_bytes::<Ack>(&bytes).expect_err("another type's bytes");
        assert!(e.to_string().contains("payload"), "{e}");
        let mut t = transition();
        t.state.data[1] = f64::NAN;
        let e = from_bytes::<Transition>(&to_bytes(&t)).expect_err("NaN");
        assert!(e.to_string().contains("state"), "{e}");
        let mut other_order = bytes.clone();
        other_order[..4].reverse();
        let e = from_bytes::<Transition>(&other_order).expect_err("other byte order");
        assert!(matches!(e, ValidationError::Protocol { .. }), "{e}");
    }
}
