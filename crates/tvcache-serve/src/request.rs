//! What a client may send: an observation, or the control message that starts an episode.
//!
//! The keys are openpi's (its LIBERO example's `observation/image`, `observation/state`,
//! `prompt`); `docs/serving.md` lists them. Keys the server does not read are ignored, so a
//! client may send more than this model takes.

use crate::msgpack::Value;

/// The request keys of camera `c`'s image: openpi's `observation/image` for the first camera,
/// `observation/image_<c>` for the others, plus openpi's `observation/wrist_image` for the
/// second.
pub fn image_keys(camera: usize) -> Vec<String> {
    match camera {
        0 => vec!["observation/image".to_owned()],
        1 => vec![
            "observation/image_1".to_owned(),
            "observation/wrist_image".to_owned(),
        ],
        c => vec![format!("observation/image_{c}")],
    }
}

/// The request key of the proprio state.
pub const STATE_KEY: &str = "observation/state";
/// The request key of the instruction.
pub const PROMPT_KEY: &str = "prompt";
/// The key of a control message.
pub const CTRL_KEY: &str = "__ctrl__";
/// The one control command: start a new episode.
pub const EPISODE_START: &str = "episode_start";

/// What this model takes, against which a request is checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Expect {
    /// Image height and width, pixels.
    pub image: (usize, usize),
    /// Cameras, in the model's order.
    pub cameras: usize,
    /// Proprio width; 0 when the model takes none (then a state is ignored).
    pub proprio: usize,
    /// Longest instruction, UTF-8 bytes.
    pub max_prompt_bytes: usize,
}

/// One request, borrowing from the message.
#[derive(Debug, Clone, PartialEq)]
pub enum Request<'a> {
    /// `{"__ctrl__": "episode_start"}`: reset the session.
    EpisodeStart,
    /// An observation to act on.
    Observe(Observed<'a>),
}

/// An observation, checked against [`Expect`].
#[derive(Debug, Clone, PartialEq)]
pub struct Observed<'a> {
    /// One RGB8 HWC image per camera, the model's size.
    pub images: Vec<&'a [u8]>,
    /// The proprio state (float32 or float64 on the wire), when the model takes one.
    pub state: Option<Vec<f32>>,
    /// The instruction.
    pub prompt: &'a str,
}

/// Why a request was refused: one line naming the key and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct RequestError(pub String);

fn refuse<T>(msg: String) -> Result<T, RequestError> {
    Err(RequestError(msg))
}

/// Reads a decoded message as a request.
pub fn parse<'a>(msg: &Value<'a>, expect: &Expect) -> Result<Request<'a>, RequestError> {
    let Value::Map(entries) = msg else {
        return refuse(format!(
            "expected a map of observation keys, got {}",
            msg.kind()
        ));
    };
    if let Some(ctrl) = msg.get(CTRL_KEY) {
        return match ctrl.as_text() {
            Some(EPISODE_START) => Ok(Request::EpisodeStart),
            _ => refuse(format!(
                "{CTRL_KEY}: expected \"{EPISODE_START}\", got {}",
                describe(ctrl)
            )),
        };
    }
    let sent = || {
        let keys: Vec<&str> = entries.iter().filter_map(|(k, _)| k.as_text()).collect();
        if keys.is_empty() {
            "none".to_owned()
        } else {
            keys.join(", ")
        }
    };
    let (h, w) = expect.image;
    let mut images = Vec::with_capacity(expect.cameras);
    for c in 0..expect.cameras {
        let keys = image_keys(c);
        let wanted = format!("uint8 [{h}, {w}, 3]");
        let Some((key, value)) = keys
            .iter()
            .find_map(|k| msg.get(k).map(|v| (k.as_str(), v)))
        else {
            return refuse(format!(
                "missing key {:?}: expected the camera image, {wanted} (keys sent: {})",
                keys[0],
                sent()
            ));
        };
        let array = ndarray(key, value)?;
        if array.dtype != Dtype::U8 || array.shape != [h, w, 3] {
            return refuse(format!("{key}: expected {wanted}, got {array}"));
        }
        images.push(array.data);
    }
    let state = match expect.proprio {
        0 => None,
        p => {
            let Some(value) = msg.get(STATE_KEY) else {
                return refuse(format!(
                    "missing key {STATE_KEY:?}: expected the proprio state, float32 [{p}] (keys sent: {})",
                    sent()
                ));
            };
            let array = ndarray(STATE_KEY, value)?;
            let values = match (array.dtype, array.shape.as_slice()) {
                (Dtype::F32, [n]) if *n == p => array
                    .data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect::<Vec<_>>(),
                (Dtype::F64, [n]) if *n == p => array
                    .data
                    .chunks_exact(8)
                    .map(|b| {
                        let mut x = [0; 8];
                        x.copy_from_slice(b);
                        f64::from_le_bytes(x) as f32
                    })
                    .collect(),
                _ => return refuse(format!("{STATE_KEY}: expected float32 [{p}], got {array}")),
            };
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                return refuse(format!(
                    "{STATE_KEY}: expected finite values, got {} at index {i}",
                    values[i]
                ));
            }
            Some(values)
        }
    };
    let max = expect.max_prompt_bytes;
    let prompt = match msg.get(PROMPT_KEY) {
        None => {
            return refuse(format!(
                "missing key {PROMPT_KEY:?}: expected the instruction, a string of at most {max} bytes (keys sent: {})",
                sent()
            ));
        }
        Some(Value::Str(s)) if s.len() <= max => *s,
        Some(Value::Str(s)) => {
            return refuse(format!(
                "{PROMPT_KEY}: expected a string of at most {max} bytes, got {} bytes",
                s.len()
            ));
        }
        Some(other) => {
            return refuse(format!(
                "{PROMPT_KEY}: expected a string, got {}",
                describe(other)
            ));
        }
    };
    Ok(Request::Observe(Observed {
        images,
        state,
        prompt,
    }))
}

/// The dtypes the server reads, by numpy's `dtype.str`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Dtype {
    U8,
    F32,
    F64,
    /// Anything else, by its name on the wire.
    Other,
}

impl Dtype {
    fn parse(s: &str) -> Dtype {
        match s {
            "|u1" | "u1" | "uint8" => Dtype::U8,
            "<f4" | "f4" | "float32" => Dtype::F32,
            "<f8" | "f8" | "float64" => Dtype::F64,
            _ => Dtype::Other,
        }
    }

    fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::Other => 1,
            Dtype::F32 => 4,
            Dtype::F64 => 8,
        }
    }
}

/// A numpy array as `msgpack_numpy` packs it.
struct NdArray<'a> {
    dtype: Dtype,
    name: &'a str,
    shape: Vec<usize>,
    data: &'a [u8],
}

impl std::fmt::Display for NdArray<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self.dtype {
            Dtype::U8 => "uint8",
            Dtype::F32 => "float32",
            Dtype::F64 => "float64",
            Dtype::Other => self.name,
        };
        write!(f, "{name} {:?}", self.shape)
    }
}

fn ndarray<'a>(key: &str, v: &Value<'a>) -> Result<NdArray<'a>, RequestError> {
    let is_array = matches!(v.get("__ndarray__"), Some(Value::Bool(true)));
    if !is_array {
        return refuse(format!(
            "{key}: expected a numpy array (a map with \"__ndarray__\", as openpi_client.msgpack_numpy packs one), got {}",
            describe(v)
        ));
    }
    let field = |name: &str| {
        v.get(name)
            .ok_or_else(|| RequestError(format!("{key}: the array has no \"{name}\" field")))
    };
    let Value::Bin(data) = *field("data")? else {
        return refuse(format!("{key}.data: expected binary data"));
    };
    let Some(name) = field("dtype")?.as_text() else {
        return refuse(format!("{key}.dtype: expected a string such as \"|u1\""));
    };
    let Value::Array(dims) = field("shape")? else {
        return refuse(format!("{key}.shape: expected an array of sizes"));
    };
    let shape = dims
        .iter()
        .map(|d| d.as_u64().and_then(|n| usize::try_from(n).ok()))
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| RequestError(format!("{key}.shape: expected non-negative integers")))?;
    let dtype = Dtype::parse(name);
    let expected = shape
        .iter()
        .try_fold(dtype.size(), |acc, &n| acc.checked_mul(n));
    if dtype != Dtype::Other && expected != Some(data.len()) {
        return refuse(format!(
            "{key}: shape {shape:?} of {name} needs {} bytes, the data holds {}",
            expected.map_or_else(|| "too many".to_owned(), |n| n.to_string()),
            data.len()
        ));
    }
    Ok(NdArray {
        dtype,
        name,
        shape,
        data,
    })
}

/// A short description of a value for an error message.
fn describe(v: &Value<'_>) -> String {
    match v {
        Value::Str(s) if s.len() <= 40 => format!("{s:?}"),
        other => other.kind().to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgpack::{Limits, Writer, decode};

    fn expect() -> Expect {
        Expect {
            image: (2, 2),
            cameras: 1,
            proprio: 2,
            max_prompt_bytes: 16,
        }
    }

    /// A request with an image of `dtype`/`shape` holding `bytes`, a float32 state of
    /// `state` values, and `prompt`.
    fn request(dtype: &str, shape: &[usize], bytes: usize, state: usize, prompt: &str) -> Vec<u8> {
        let mut w = Writer::default();
        w.map(3).str("observation/image").map(4);
        w.bin(b"__ndarray__").bool(true);
        w.bin(b"data").bin(&vec![7; bytes]);
        w.bin(b"dtype").str(dtype);
        w.bin(b"shape").array(shape.len());
        for &n in shape {
            w.uint(n as u64);
        }
        w.str("observation/state")
            .ndarray_f32(&[state], &vec![0.5; state]);
        w.str("prompt").str(prompt);
        w.buf
    }

    fn check(bytes: &[u8], expected: Result<Request<'_>, &str>) {
        let value = decode(bytes, Limits::WIRE).expect("valid msgpack");
        let got = parse(&value, &expect()).map_err(|e| e.0);
        assert_eq!(got, expected.map_err(str::to_owned));
    }

    #[test]
    fn reads_an_observation() {
        let pixels = [7u8; 12];
        check(
            &request("|u1", &[2, 2, 3], 12, 2, "open it"),
            Ok(Request::Observe(Observed {
                images: vec![&pixels],
                state: Some(vec![0.5, 0.5]),
                prompt: "open it",
            })),
        );
    }

    #[test]
    fn names_the_key_and_what_was_expected() {
        check(
            &request("<f4", &[2, 2, 3], 48, 2, "x"),
            Err("observation/image: expected uint8 [2, 2, 3], got float32 [2, 2, 3]"),
        );
        check(
            &request("|u1", &[4, 4, 3], 48, 2, "x"),
            Err("observation/image: expected uint8 [2, 2, 3], got uint8 [4, 4, 3]"),
        );
        check(
            &request("|u1", &[2, 2, 3], 11, 2, "x"),
            Err("observation/image: shape [2, 2, 3] of |u1 needs 12 bytes, the data holds 11"),
        );
        check(
            &request("|u1", &[2, 2, 3], 12, 3, "x"),
            Err("observation/state: expected float32 [2], got float32 [3]"),
        );
        check(
            &request("|u1", &[2, 2, 3], 12, 2, "a prompt far too long"),
            Err("prompt: expected a string of at most 16 bytes, got 21 bytes"),
        );
        let mut w = Writer::default();
        w.map(1).str("prompt").str("x");
        check(
            &w.buf,
            Err(
                "missing key \"observation/image\": expected the camera image, uint8 [2, 2, 3] (keys sent: prompt)",
            ),
        );
        let mut w = Writer::default();
        w.array(0);
        check(
            &w.buf,
            Err("expected a map of observation keys, got an array"),
        );
    }

    #[test]
    fn a_second_camera_is_read_under_either_name() {
        let two = Expect {
            cameras: 2,
            proprio: 0,
            ..expect()
        };
        let image = |w: &mut Writer, key: &str, fill: u8| {
            w.str(key).map(4);
            w.bin(b"__ndarray__").bool(true);
            w.bin(b"data").bin(&[fill; 12]);
            w.bin(b"dtype").str("|u1");
            w.bin(b"shape").array(3).uint(2).uint(2).uint(3);
        };
        for second in ["observation/image_1", "observation/wrist_image"] {
            let mut w = Writer::default();
            w.map(3);
            image(&mut w, "observation/image", 1);
            image(&mut w, second, 2);
            w.str("prompt").str("x");
            let value = decode(&w.buf, Limits::WIRE).expect("valid msgpack");
            let Ok(Request::Observe(obs)) = parse(&value, &two) else {
                panic!("{second}: not read");
            };
            assert_eq!(obs.images, vec![&[1u8; 12][..], &[2u8; 12][..]]);
            // The model takes no state: none is needed.
            assert_eq!(obs.state, None);
        }
        let mut w = Writer::default();
        w.map(2);
        image(&mut w, "observation/image", 1);
        w.str("prompt").str("x");
        let value = decode(&w.buf, Limits::WIRE).expect("valid msgpack");
        assert_eq!(
            parse(&value, &two).map_err(|e| e.0),
            Err("missing key \"observation/image_1\": expected the camera image, uint8 [2, 2, 3] (keys sent: observation/image, prompt)".to_owned())
        );
    }

    #[test]
    fn reads_the_control_message() {
        let mut w = Writer::default();
        w.map(1).str("__ctrl__").str("episode_start");
        check(&w.buf, Ok(Request::EpisodeStart));
        let mut w = Writer::default();
        w.map(1).str("__ctrl__").str("stop");
        check(
            &w.buf,
            Err("__ctrl__: expected \"episode_start\", got \"stop\""),
        );
    }
}
