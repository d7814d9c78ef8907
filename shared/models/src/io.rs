//! Model files: a 32-byte header (magic, format version, model kind, dims, payload length,
//! CRC-32 over header and payload) followed by the bincode-2 (serde, standard config)
//! payload. Anything truncated, bit-flipped or of the wrong kind is refused with
//! [`ModelError::Corrupt`] naming the problem.

use crate::ModelError;
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::path::Path;

/// First bytes of every model file.
pub const MAGIC: [u8; 8] = *b"TLMODEL\0";
/// Version of the payload layout; bump on any change of the serialized structs.
/// 2: the NN config names its error targets and the NN stores each sample's prequential
/// residual. 3: the NN config names its propagation mode and error term. 4: the NN
/// stores the fold nets of cross-validated error targets. 5: the NN config names its
/// linear part and the NN stores it. 6: the NN config names the weight of the fold nets'
/// disagreement and the NN stores each fold net's linear part. 7: the NN config names
/// its error calibration, an input that never varied is ignored (infinite scale), and
/// the pouring task's models predict the learned part of states that carry the
/// episode's context.
pub const FORMAT_VERSION: u16 = 7;
/// The oldest version this build still reads: models of older formats were trained on
/// other states and are refused.
pub const OLDEST_READABLE: u16 = 7;
/// Header length in bytes.
pub const HEADER_LEN: usize = 32;
/// Largest payload accepted (guards allocations while decoding).
pub const MAX_PAYLOAD: usize = 1 << 30;

/// Which model a file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// [`crate::StochasticNn`].
    Nn,
    /// [`crate::Lwr`].
    Lwr,
}

impl ModelKind {
    fn code(self) -> u8 {
        match self {
            Self::Nn => 1,
            Self::Lwr => 2,
        }
    }

    fn from_code(c: u8) -> Option<Self> {
        match c {
            1 => Some(Self::Nn),
            2 => Some(Self::Lwr),
            _ => None,
        }
    }
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Nn => "stochastic NN",
            Self::Lwr => "LWR",
        })
    }
}

/// The decoded header of a model file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Payload format version, within `OLDEST_READABLE..=FORMAT_VERSION`.
    pub version: u16,
    /// Which model the payload holds.
    pub kind: ModelKind,
    /// The model's input dimension (state and action concatenated).
    pub in_dim: usize,
    /// The model's output dimension.
    pub out_dim: usize,
    /// Payload bytes after the header (at most [`MAX_PAYLOAD`]).
    pub payload_len: usize,
}

impl Header {
    /// The error of a payload whose model dims (`in_dim → out_dim`) are not the header's.
    pub(crate) fn dims_error(&self, in_dim: usize, out_dim: usize) -> ModelError {
        ModelError::Corrupt(format!(
            "dims in the header ({} → {}) differ from the model's ({in_dim} → {out_dim})",
            self.in_dim, self.out_dim
        ))
    }
}

fn crc(header28: &[u8], payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(header28);
    h.update(payload);
    h.finalize()
}

/// Encodes `value` with a header.
pub fn encode<T: Serialize>(
    kind: ModelKind,
    in_dim: usize,
    out_dim: usize,
    value: &T,
) -> Result<Vec<u8>, ModelError> {
    let payload =
        bincode::serde::encode_to_vec(value, bincode::config::standard()).map_err(|e| {
            ModelError::Invalid {
                what: "model for encoding",
                why: e.to_string(),
            }
        })?;
    let dim32 = |d: usize| {
        u32::try_from(d).map_err(|_| ModelError::Invalid {
            what: "model dimension",
            why: format!("{d} does not fit the header"),
        })
    };
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.push(kind.code());
    out.push(0);
    out.extend_from_slice(&dim32(in_dim)?.to_le_bytes());
    out.extend_from_slice(&dim32(out_dim)?.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    let c = crc(&out, &payload);
    out.extend_from_slice(&c.to_le_bytes());
    out.extend_from_slice(&payload);
    Ok(out)
}

fn le_u32(b: &[u8]) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[..4]);
    u32::from_le_bytes(a)
}

/// Reads and checks the header and checksum of a model file (without decoding it).
pub fn read_header(bytes: &[u8]) -> Result<Header, ModelError> {
    let c = |s: String| ModelError::Corrupt(s);
    if bytes.len() < HEADER_LEN {
        return Err(c(format!(
            "truncated: {} bytes, shorter than the {HEADER_LEN}-byte header",
            bytes.len()
        )));
    }
    if bytes[..8] != MAGIC {
        return Err(c("not a tasklevel model file (bad magic)".into()));
    }
    let version = u16::from_le_bytes([bytes[8], bytes[9]]);
    if !(OLDEST_READABLE..=FORMAT_VERSION).contains(&version) {
        let age = if version < FORMAT_VERSION {
            "an older"
        } else {
            "a newer"
        };
        return Err(c(format!(
            "format version {version} is not supported (this build reads versions \
             {OLDEST_READABLE} to {FORMAT_VERSION}): the file was written by {age} build; \
             rebuild the model from its samples (the learner retrains from its transition \
             log)"
        )));
    }
    let in_dim = le_u32(&bytes[12..16]) as usize;
    let out_dim = le_u32(&bytes[16..20]) as usize;
    let mut l = [0u8; 8];
    l.copy_from_slice(&bytes[20..28]);
    let payload_len = u64::from_le_bytes(l);
    let present = (bytes.len() - HEADER_LEN) as u64;
    if payload_len != present {
        return Err(c(if payload_len > present {
            format!(
                "truncated: the header announces {payload_len} payload bytes, {present} present"
            )
        } else {
            format!(
                "{} trailing bytes after the announced {payload_len}-byte payload",
                present - payload_len
            )
        }));
    }
    let stored = le_u32(&bytes[28..32]);
    let computed = crc(&bytes[..28], &bytes[HEADER_LEN..]);
    if stored != computed {
        return Err(c(format!(
            "checksum mismatch (stored {stored:08x}, computed {computed:08x}): the file is damaged"
        )));
    }
    let kind = ModelKind::from_code(bytes[10])
        .ok_or_else(|| c(format!("unknown model kind code {}", bytes[10])))?;
    if payload_len as usize > MAX_PAYLOAD {
        return Err(c(format!(
            "payload of {payload_len} bytes exceeds the {MAX_PAYLOAD}-byte limit"
        )));
    }
    Ok(Header {
        version,
        kind,
        in_dim,
        out_dim,
        payload_len: payload_len as usize,
    })
}

/// Checks the header and decodes the payload of a model of the expected kind.
pub fn decode<T: DeserializeOwned>(
    bytes: &[u8],
    expected: ModelKind,
) -> Result<(Header, T), ModelError> {
    let h = read_header(bytes)?;
    if h.kind != expected {
        return Err(ModelError::Corrupt(format!(
            "model kind mismatch: the file holds a {} model, a {expected} model was expected",
            h.kind
        )));
    }
    let cfg = bincode::config::standard().with_limit::<MAX_PAYLOAD>();
    let (value, used): (T, usize) = bincode::serde::decode_from_slice(&bytes[HEADER_LEN..], cfg)
        .map_err(|e| ModelError::Corrupt(format!("payload does not decode: {e}")))?;
    if used != h.payload_len {
        return Err(ModelError::Corrupt(format!(
            "payload decodes from {used} of its {} bytes",
            h.payload_len
        )));
    }
    Ok((h, value))
}

/// Writes bytes to `path` through a temporary file and a rename.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let io = |e: std::io::Error| ModelError::Io {
        path: path.display().to_string(),
        source: e,
    };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads a whole file.
pub fn read_file(path: &Path) -> Result<Vec<u8>, ModelError> {
    std::fs::read(path).map_err(|e| ModelError::Io {
        path: path.display().to_string(),
        source: e,
    })
}
