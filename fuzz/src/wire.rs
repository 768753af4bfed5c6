//! The `headers` target: the message headers a service reads from shared memory that another
//! process wrote (`dejavu_protocol::messages`). An input is a kind byte, then the header's
//! bytes (as many as it has, zero-padded when the input is short), then the payload. Each
//! header is checked with its `validate`, the way its receiver does, and every accessor is run;
//! a finding is a panic, a header that validates while its sizes or indices do not hold, or an
//! error that does not name its message.

use std::mem::size_of;

use dejavu_protocol::{
    DescriptorHeader, FrameHeader, LoopClosure, MapAck, Name, PROTOCOL_VERSION, PixelFormat,
    QueryHeader, QueryKind, ResponseHeader, status,
};

/// The frame-size limit the checks run under (a small one: the payload comes from the input).
const MAX_FRAME_BYTES: usize = 1 << 16;
/// `mapper.k_max` for query checks.
const K_MAX: u32 = 64;

/// The headers this target reads, by their kind byte (`input[0] % 6`).
#[derive(Clone, Copy)]
enum Kind {
    Frame,
    Descriptor,
    Ack,
    Closure,
    Query,
    Response,
}

impl Kind {
    const ALL: [Kind; 6] =
        [Kind::Frame, Kind::Descriptor, Kind::Ack, Kind::Closure, Kind::Query, Kind::Response];
}

/// Plain old data that can be read from any bytes.
///
/// # Safety
/// Implementors are `repr(C)` structs of integers, floats and byte arrays only, for which every
/// bit pattern is a valid value.
unsafe trait Pod: Copy + Default {}
// SAFETY: each is `repr(C)` of u16/u32/u64/f32/f64 fields and `FixedStr` (u32 + [u8; N]) or
// arrays of such structs (the wire-layout tests in dejavu-protocol pin the fields).
unsafe impl Pod for FrameHeader {}
// SAFETY: as above.
unsafe impl Pod for DescriptorHeader {}
// SAFETY: as above.
unsafe impl Pod for MapAck {}
// SAFETY: as above.
unsafe impl Pod for LoopClosure {}
// SAFETY: as above.
unsafe impl Pod for QueryHeader {}
// SAFETY: as above.
unsafe impl Pod for ResponseHeader {}

/// A `T` from the first bytes of `input` (zero-padded), and the bytes after it: what a receiver
/// sees of a header and its payload.
fn split<T: Pod>(input: &[u8]) -> (T, &[u8]) {
    let mut v = T::default();
    let n = size_of::<T>().min(input.len());
    // SAFETY: `T: Pod` makes any bytes a valid `T`; `n` bytes fit in both `input` and `v`, which
    // do not overlap.
    unsafe {
        std::ptr::copy_nonoverlapping(input.as_ptr(), (&raw mut v).cast::<u8>(), n);
    }
    (v, input.get(size_of::<T>()..).unwrap_or(&[]))
}

fn bytes_of<T: Pod>(v: &T) -> Vec<u8> {
    let mut out = vec![0u8; size_of::<T>()];
    // SAFETY: reads `size_of::<T>()` bytes of `v` into a buffer of that size. Padding bytes of
    // `T` may be uninitialised, but these types have explicit padding fields and a default
    // value was written through every field before.
    unsafe {
        std::ptr::copy_nonoverlapping((&raw const *v).cast::<u8>(), out.as_mut_ptr(), out.len());
    }
    out
}

/// An error must name the message it is about.
fn named(e: impl std::fmt::Display) -> Result<(), String> {
    let t = e.to_string();
    if ["frame", "descriptor", "ack", "closure", "query", "response"].iter().any(|w| t.contains(w))
    {
        Ok(())
    } else {
        Err(format!("error does not name its message: {t}"))
    }
}

/// Runs one input. `Err` is a finding.
pub fn run(input: &[u8]) -> Result<(), String> {
    let Some((&k, rest)) = input.split_first() else { return Ok(()) };
    match Kind::ALL[usize::from(k) % Kind::ALL.len()] {
        Kind::Frame => frame(rest),
        Kind::Descriptor => descriptor(rest),
        Kind::Ack => {
            let (a, _) = split::<MapAck>(rest);
            let _ = (a.is_control(), a.is_end_of_stream(), format!("{a:?}"));
            a.validate().or_else(named)
        }
        Kind::Closure => {
            let (c, _) = split::<LoopClosure>(rest);
            let _ = (c.status_name(), c.matched(), c.is_accepted(), format!("{c:?}"));
            match c.validate() {
                Ok(()) if c.layer.try_as_str().is_err() => {
                    Err("closure with a bad layer name validated".into())
                }
                Ok(()) => Ok(()),
                Err(e) => named(e),
            }
        }
        Kind::Query => {
            let (q, payload) = split::<QueryHeader>(rest);
            let values = payload.len() / 4;
            match q.validate(values, K_MAX) {
                Ok(kind) => {
                    if kind != QueryKind::Stats && (q.k == 0 || q.k > K_MAX) {
                        return Err(format!("query with k = {} validated", q.k));
                    }
                    if kind == QueryKind::ByDescriptor && q.dim as usize != values {
                        return Err("query dim differs from its payload but validated".into());
                    }
                    Ok(())
                }
                Err(e) => named(e),
            }
        }
        Kind::Response => {
            let (r, _) = split::<ResponseHeader>(rest);
            let _ =
                (r.stages().len(), r.message.as_str(), status::name(r.status), format!("{r:?}"));
            match r.validate() {
                Ok(()) => match r.try_stages() {
                    Ok(s) if s.len() == r.stage_count as usize => Ok(()),
                    _ => Err(format!("response with stage_count {} validated", r.stage_count)),
                },
                Err(e) => named(e),
            }
        }
    }
}

/// What the extractor does with a frame: validate, then read the pixels as the format says.
fn frame(rest: &[u8]) -> Result<(), String> {
    let (h, payload) = split::<FrameHeader>(rest);
    let _ = format!("{h:?}");
    if h.is_end_of_stream() {
        return h.validate_end_of_stream(payload.len()).or_else(named);
    }
    let format = match h.validate(payload.len(), MAX_FRAME_BYTES) {
        Ok(f) => f,
        Err(e) => return named(e),
    };
    let (w, hh) = (h.width as usize, h.height as usize);
    let need = w.checked_mul(hh).and_then(|p| p.checked_mul(format.channels()));
    if need != Some(payload.len()) {
        return Err(format!("{w}x{hh} {} validated for {} bytes", format.name(), payload.len()));
    }
    // the extractor's gray expansion and a pass over every row, as the preprocessing reads it
    let rgb: Vec<u8> = match format {
        PixelFormat::Rgb8 => payload.to_vec(),
        PixelFormat::Gray8 => payload.iter().flat_map(|&g| [g, g, g]).collect(),
    };
    let sum: u64 = rgb.chunks_exact(w * 3).take(hh).map(|r| u64::from(r[r.len() - 1])).sum();
    std::hint::black_box(sum);
    Ok(())
}

/// What the mapper does with a descriptor: validate against the payload, then use its names.
fn descriptor(rest: &[u8]) -> Result<(), String> {
    let (h, payload) = split::<DescriptorHeader>(rest);
    let _ = format!("{h:?}");
    let values: Vec<f32> =
        payload.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let expected = (h.seq % 2 == 0).then_some(values.len());
    match h.validate(&values, expected) {
        Ok(()) => {
            if h.layer_index >= h.layer_count || h.dim as usize != values.len() {
                return Err(format!(
                    "descriptor layer {} of {}, dim {} for {} values validated",
                    h.layer_index,
                    h.layer_count,
                    h.dim,
                    values.len()
                ));
            }
            if h.model.try_as_str().is_err() || h.layer.try_as_str().is_err() {
                return Err("descriptor with a bad name validated".into());
            }
            Ok(())
        }
        Err(e) => named(e),
    }
}

/// Valid headers of every kind (with small payloads), and a few just past a limit.
pub fn seeds() -> Vec<Vec<u8>> {
    let with = |k: u8, header: Vec<u8>, payload: &[u8]| {
        let mut v = vec![k];
        v.extend(header);
        v.extend_from_slice(payload);
        v
    };
    let name = |s: &str| Name::new(s).unwrap_or_default();
    let frame = FrameHeader {
        width: 4,
        height: 2,
        pixel_format: PixelFormat::Rgb8.code(),
        prev_seq: 2,
        generation: 7,
        ..FrameHeader::new(3)
    };
    let gray = FrameHeader { pixel_format: PixelFormat::Gray8.code(), ..frame };
    let eos = FrameHeader { prev_seq: 3, ..FrameHeader::end_of_stream(4) };
    let desc = DescriptorHeader {
        dim: 4,
        model: name("squeezenet"),
        layer: name("pool5"),
        layer_index: 0,
        layer_count: 1,
        prev_seq: 2,
        ..DescriptorHeader::new(3)
    };
    let values: Vec<u8> = [0.5f32, 0.5, 0.5, 0.5].iter().flat_map(|v| v.to_le_bytes()).collect();
    let ack = MapAck {
        version: PROTOCOL_VERSION,
        flags: dejavu_protocol::ACK_DURABLE,
        seq: 3,
        map_len: 4,
        last_seq: 3,
        generation: 7,
        _reserved: 0,
    };
    let closure = LoopClosure {
        version: PROTOCOL_VERSION,
        matcher: dejavu_protocol::matcher::SEQUENCE,
        layer: name("pool5"),
        ..Default::default()
    };
    let query = QueryHeader::new(QueryKind::ByDescriptor, 3, 5, 4);
    let mut response = ResponseHeader::error(status::UNKNOWN_SEQ, "no seq 99");
    response.stage_count = 2;
    response.stages[1].stage = 1;
    response.stats.model = name("squeezenet");
    vec![
        with(0, bytes_of(&frame), &[7u8; 24]),
        with(0, bytes_of(&gray), &[9u8; 8]),
        with(0, bytes_of(&eos), &[]),
        with(1, bytes_of(&desc), &values),
        with(2, bytes_of(&ack), &[]),
        with(3, bytes_of(&closure), &[]),
        with(4, bytes_of(&query), &values),
        with(4, bytes_of(&QueryHeader::new(QueryKind::Stats, 0, 0, 0)), &[]),
        with(5, bytes_of(&response), &[]),
    ]
}

/// Field values worth inserting: limits and the codes the headers know.
pub const TOKENS: &[&[u8]] = &[
    &PROTOCOL_VERSION.to_le_bytes(),
    &[0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff],
    &[48, 0, 0, 0],
    &[49, 0, 0, 0],
    &[200, 0, 0, 0],
    &[16, 0, 0, 0],
    &[17, 0, 0, 0],
    &[0xc3],
    &[0x80],
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_seed_validates_and_a_bad_field_is_refused_naming_its_message() {
        for (i, s) in seeds().iter().enumerate() {
            assert_eq!(run(s), Ok(()), "seed {i}");
        }
        // the descriptor seed with layer_index past layer_count: refused, not a finding
        let mut s = seeds()[3].clone();
        let at = 1 + std::mem::offset_of!(DescriptorHeader, layer_index);
        s[at] = 5;
        let (h, payload) = split::<DescriptorHeader>(&s[1..]);
        assert_eq!((h.layer_index, payload.len()), (5, 16));
        assert_eq!(run(&s), Ok(()));
        assert!(h.validate(&[0.5; 4], None).is_err());
    }
}
