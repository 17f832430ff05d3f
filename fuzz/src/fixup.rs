//! Repairs applied to a mutated input before it is run, so that mutations reach the checks
//! behind a format's framing instead of all stopping at the first one: a length field
//! rewritten to the JSON header's new length, a trailing sha256 recomputed, a checksum in a
//! JSON field rewritten. Each target applies them to most inputs, not all (the framing checks
//! themselves are fuzzed by the rest).

use sha2::{Digest, Sha256};

/// Where the JSON object starting at `bytes[start]` (a `{`) ends: the index after its closing
/// brace, with strings and escapes skipped. `None` when it does not start there or never closes.
pub fn json_object_end(bytes: &[u8], start: usize) -> Option<usize> {
    if bytes.get(start) != Some(&b'{') {
        return None;
    }
    let (mut depth, mut in_string, mut escaped) = (0usize, false, false);
    for (i, &b) in bytes.iter().enumerate().skip(start) {
        if in_string {
            match (escaped, b) {
                (true, _) => escaped = false,
                (false, b'\\') => escaped = true,
                (false, b'"') => in_string = false,
                _ => {}
            }
            continue;
        }
        match b {
            b'"' => in_string = true,
            b'{' | b'[' => depth += 1,
            b'}' | b']' => {
                depth = depth.checked_sub(1)?;
                if depth == 0 {
                    return Some(i + 1);
                }
            }
            _ => {}
        }
    }
    None
}

/// Rewrites the little-endian length field of `width` bytes at `at` to the length of the JSON
/// object that follows it (and the spaces padding it), as the format's writer would. Leaves
/// the input alone when it has no such object.
pub fn resync_json_length(input: &mut [u8], at: usize, width: usize) {
    let start = at + width;
    let Some(mut end) = json_object_end(input, start) else {
        return;
    };
    while input.get(end) == Some(&b' ') {
        end += 1;
    }
    let len = ((end - start) as u64).to_le_bytes();
    input[at..start].copy_from_slice(&len[..width]);
}

/// Replaces the last 32 bytes with the sha256 of everything before them.
pub fn reseal_sha256_trailer(input: &mut [u8]) {
    if input.len() < 32 {
        return;
    }
    let body = input.len() - 32;
    let digest = Sha256::digest(&input[..body]);
    input[body..].copy_from_slice(&digest);
}

/// The value of the first JSON string field `"name": "..."` in `json`, as a byte range.
fn string_field_range(json: &[u8], name: &str) -> Option<std::ops::Range<usize>> {
    let key = format!("\"{name}\"");
    let at = json.windows(key.len()).position(|w| w == key.as_bytes())? + key.len();
    let open = at + json[at..].iter().position(|&b| b == b'"')? + 1;
    let close = open + json[open..].iter().position(|&b| b == b'"')?;
    Some(open..close)
}

/// `json` with the value of its first string field `name` replaced by `value` (unchanged when
/// it has no such field).
pub fn with_string_field(json: &[u8], name: &str, value: &str) -> Vec<u8> {
    let mut out = json.to_vec();
    if let Some(range) = string_field_range(json, name) {
        out.splice(range, value.bytes());
    }
    out
}

/// Splits a two-part input, `[u32 LE length of part 1][part 1][part 2]` (the form of the
/// checkpoint target: metadata JSON, then weights); a length past the end takes everything.
pub fn split_two(input: &[u8]) -> (&[u8], &[u8]) {
    let Some(len) = input.get(..4) else {
        return (input, &[]);
    };
    let len = u32::from_le_bytes(len.try_into().unwrap()) as usize;
    let rest = &input[4..];
    rest.split_at(len.min(rest.len()))
}

/// The two-part input of `first` and `second` (the inverse of [`split_two`]).
pub fn join_two(first: &[u8], second: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + first.len() + second.len());
    out.extend_from_slice(&(first.len() as u32).to_le_bytes());
    out.extend_from_slice(first);
    out.extend_from_slice(second);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_ends_skip_strings_and_nesting() {
        let text = br#"xx{"a":"}\"{","b":[{}]}  tail"#;
        assert_eq!(json_object_end(text, 2), Some(23));
        assert_eq!(json_object_end(text, 0), None);
        assert_eq!(json_object_end(b"{\"a\":[", 0), None);
    }

    #[test]
    fn lengths_follow_the_json_and_its_padding() {
        let mut input = b"\0\0{\"k\":1}   rest".to_vec();
        resync_json_length(&mut input, 0, 2);
        assert_eq!(&input[..2], &[10, 0]);
        let mut broken = b"\x05\0{\"k\":1".to_vec();
        resync_json_length(&mut broken, 0, 2);
        assert_eq!(&broken[..2], &[5, 0], "no object: left alone");
    }

    #[test]
    fn checksums_and_fields_are_rewritten() {
        let mut input = vec![7u8; 40];
        reseal_sha256_trailer(&mut input);
        assert_eq!(&input[8..], Sha256::digest([7u8; 8]).as_slice());
        let json = br#"{"weights_file":"a","weights_sha256":"old","x":1}"#;
        assert_eq!(
            with_string_field(json, "weights_sha256", "new"),
            br#"{"weights_file":"a","weights_sha256":"new","x":1}"#
        );
        assert_eq!(with_string_field(b"{}", "weights_sha256", "new"), b"{}");
    }

    #[test]
    fn two_part_inputs_round_trip() {
        let joined = join_two(b"meta", b"weights");
        assert_eq!(split_two(&joined), (&b"meta"[..], &b"weights"[..]));
        assert_eq!(split_two(b"\xff\0\0\0ab"), (&b"ab"[..], &b""[..]));
        assert_eq!(split_two(b"ab"), (&b"ab"[..], &b""[..]));
    }
}
