//! The Zenoh side: the session (a peer on TCP endpoints, no multicast discovery) and
//! the payloads as bytes.

use crate::config::TunnelConfig;
use anyhow::{Context, Result, anyhow};
use tasklevel_msgs::ModelUpdate;
use tasklevel_msgs::wire::{self, Wire};
use zenoh::Wait;

/// Opens the Zenoh session of `config`: a peer listening on `listen` and connecting to
/// `connect` (in the background, retried every second at most, and again after a link
/// drops). Multicast scouting is off, so only the named endpoints are reached.
pub fn open_session(config: &TunnelConfig) -> Result<zenoh::Session> {
    let json = |v: &[String]| serde_json_array(v);
    let mut z = zenoh::Config::default();
    let settings = [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("listen/endpoints", json(&config.listen)),
        ("connect/endpoints", json(&config.connect)),
        (
            "connect/retry",
            "{ period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2 }".into(),
        ),
    ];
    for (key, value) in settings {
        z.insert_json5(key, &value)
            .map_err(|e| anyhow!("zenoh config {key} = {value}: {e}"))?;
    }
    zenoh::open(z)
        .wait()
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| {
            format!(
                "opening the Zenoh session (listen {:?}, connect {:?})",
                config.listen, config.connect
            )
        })
}

/// `["a", "b"]` for endpoint strings (they hold no quotes or backslashes: checked by
/// the config).
fn serde_json_array(values: &[String]) -> String {
    let quoted: Vec<String> = values.iter().map(|v| format!("\"{v}\"")).collect();
    format!("[{}]", quoted.join(", "))
}

/// A model update on the wire: the header's bytes, then the model's.
pub fn model_to_bytes(header: &ModelUpdate, payload: &[u8]) -> Vec<u8> {
    let mut bytes = wire::to_bytes(header);
    bytes.extend_from_slice(payload);
    bytes
}

/// What tells two model updates apart: version and checksum, as a state query's
/// payload (little-endian).
pub fn model_id(header: &ModelUpdate) -> [u8; 12] {
    let mut id = [0u8; 12];
    id[..8].copy_from_slice(&header.version.to_le_bytes());
    id[8..].copy_from_slice(&header.checksum.to_le_bytes());
    id
}

/// The header and model of a model update's bytes, checked (header, length, checksum).
pub fn model_from_bytes(bytes: &[u8]) -> Result<(ModelUpdate, &[u8]), String> {
    let head = std::mem::size_of::<ModelUpdate>();
    if bytes.len() < head {
        return Err(format!(
            "a model update of {} bytes is shorter than its header ({head})",
            bytes.len()
        ));
    }
    let header: ModelUpdate = decode(&bytes[..head])?;
    let payload = &bytes[head..];
    header
        .validate_payload(payload)
        .map_err(|e| e.to_string())?;
    Ok((header, payload))
}

/// [`wire::from_bytes`] with the reason as text.
pub fn decode<T: Wire>(bytes: &[u8]) -> Result<T, String> {
    wire::from_bytes(bytes).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tasklevel_msgs::{Header, MODEL_KIND_NN, crc32};

    #[test]
    fn a_model_update_crosses_and_a_damaged_one_is_refused() {
        let model = vec![7u8, 1, 2, 3, 250];
        let header = ModelUpdate {
            header: Header::new(1, 3, 0, 2, 0.0),
            version: 12,
            kind: MODEL_KIND_NN,
            input_dim: 5,
            output_dim: 4,
            checksum: crc32(&model),
            payload_len: model.len() as u64,
        };
        let bytes = model_to_bytes(&header, &model);
        let (h, m) = model_from_bytes(&bytes).expect("valid");
        assert_eq!((h, m), (header, &model[..]));
        let mut damaged = bytes.clone();
        *damaged.last_mut().expect("bytes") ^= 1;
        let e = model_from_bytes(&damaged).expect_err("checksum");
        assert!(e.contains("checksum") || e.contains("CRC"), "{e}");
        let e = model_from_bytes(&bytes[..bytes.len() - 1]).expect_err("cut");
        assert!(!e.is_empty());
        let e = model_from_bytes(&bytes[..10]).expect_err("no header");
        assert!(e.contains("shorter than its header"), "{e}");
    }
}
