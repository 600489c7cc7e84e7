//! A small reader and writer for NumPy's `.npy` arrays inside `.npz` archives, the on-disk
//! form of Skyhook datasets (`numpy.load(path)` opens one).
//!
//! Only what datasets need: little-endian `f64` and `i64` arrays of any shape in C order, and
//! 0-d unicode strings. Archives are written uncompressed; both stored and deflated members
//! are read, so files re-saved by `numpy.savez_compressed` load too.

use std::collections::BTreeMap;
use std::io::{Read, Seek, Write};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum NpzError {
    #[error("not a readable .npz archive: {0}")]
    Archive(#[from] zip::result::ZipError),
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("array {name:?}: {reason}")]
    Array { name: String, reason: String },
    #[error("array {0:?} is missing")]
    Missing(String),
}

fn bad(name: &str, reason: impl Into<String>) -> NpzError {
    NpzError::Array {
        name: name.to_string(),
        reason: reason.into(),
    }
}

/// The element data of one array.
#[derive(Debug, Clone, PartialEq)]
pub enum Elements {
    F64(Vec<f64>),
    I64(Vec<i64>),
    /// A 0-d unicode string (`<U` dtype).
    Text(String),
}

/// One array: its shape and elements in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub elements: Elements,
}

impl Array {
    pub fn f64(shape: Vec<usize>, values: Vec<f64>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        Self {
            shape,
            elements: Elements::F64(values),
        }
    }
    pub fn i64(shape: Vec<usize>, values: Vec<i64>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        Self {
            shape,
            elements: Elements::I64(values),
        }
    }
    pub fn scalar_f64(value: f64) -> Self {
        Self::f64(vec![], vec![value])
    }
    pub fn scalar_i64(value: i64) -> Self {
        Self::i64(vec![], vec![value])
    }
    pub fn text(value: &str) -> Self {
        Self {
            shape: vec![],
            elements: Elements::Text(value.to_string()),
        }
    }

    fn descr(&self) -> String {
        match &self.elements {
            Elements::F64(_) => "<f8".into(),
            Elements::I64(_) => "<i8".into(),
            Elements::Text(s) => format!("<U{}", s.chars().count().max(1)),
        }
    }

    /// The array in `.npy` format version 1.0.
    pub fn to_npy(&self) -> Vec<u8> {
        let shape = match self.shape.len() {
            0 => "()".to_string(),
            1 => format!("({},)", self.shape[0]),
            _ => format!(
                "({})",
                self.shape
                    .iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        let mut header = format!(
            "{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}",
            self.descr(),
            shape
        );
        // magic (6) + version (2) + header length (2) + header, padded with spaces to a
        // multiple of 64 and ended by a newline.
        let unpadded = 10 + header.len() + 1;
        header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
        header.push('\n');
        let mut out = Vec::with_capacity(10 + header.len() + 8 * self.len());
        out.extend_from_slice(b"\x93NUMPY\x01\x00");
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        match &self.elements {
            Elements::F64(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            Elements::I64(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            Elements::Text(s) => {
                s.chars()
                    .for_each(|c| out.extend_from_slice(&(c as u32).to_le_bytes()));
                if s.is_empty() {
                    out.extend_from_slice(&0u32.to_le_bytes());
                }
            }
        }
        out
    }

    fn len(&self) -> usize {
        match &self.elements {
            Elements::F64(v) => v.len(),
            Elements::I64(v) => v.len(),
            Elements::Text(s) => s.len(),
        }
    }

    /// Parses one `.npy` file; `name` is used in errors.
    pub fn from_npy(name: &str, bytes: &[u8]) -> Result<Self, NpzError> {
        let header = NpyHeader::parse(name, bytes)?;
        let elements = header.elements(name, &bytes[header.data_start..])?;
        Ok(Self {
            shape: header.shape,
            elements,
        })
    }
}

/// What the header of one `.npy` file says its data bytes hold.
struct NpyHeader<'a> {
    /// The dtype, e.g. `<f8`.
    descr: &'a str,
    shape: Vec<usize>,
    /// Elements in the shape (a 0-d array holds one).
    count: usize,
    /// Where the data bytes start.
    data_start: usize,
}

impl<'a> NpyHeader<'a> {
    /// Reads the magic, the version and the header dict of `bytes`; `name` is used in errors.
    fn parse(name: &str, bytes: &'a [u8]) -> Result<Self, NpzError> {
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
            return Err(bad(name, "not an .npy array (bad magic)"));
        }
        let (header_len, header_start) = match bytes[6] {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 if bytes.len() >= 12 => (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            ),
            v => return Err(bad(name, format!("unsupported .npy version {v}"))),
        };
        let data_start = header_start + header_len;
        let header = bytes
            .get(header_start..data_start)
            .ok_or_else(|| bad(name, "truncated header"))?;
        let header = std::str::from_utf8(header).map_err(|_| bad(name, "header is not UTF-8"))?;
        let descr = dict_value(header, "descr").ok_or_else(|| bad(name, "no descr"))?;
        let descr = descr.trim_matches(|c| c == '\'' || c == '"');
        if dict_value(header, "fortran_order").map(str::trim) == Some("True") {
            return Err(bad(name, "Fortran-ordered arrays are not supported"));
        }
        let shape_text = dict_value(header, "shape").ok_or_else(|| bad(name, "no shape"))?;
        let shape: Vec<usize> = shape_text
            .trim_matches(|c| c == '(' || c == ')')
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<usize>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad(name, format!("bad shape {shape_text}")))?;
        // Checked: a corrupt header's shape must not overflow (it is compared with the bytes
        // actually there, never allocated).
        let count = shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .ok_or_else(|| bad(name, format!("shape {shape_text} is too large")))?;
        Ok(Self {
            descr,
            shape,
            count,
            data_start,
        })
    }

    /// Decodes `data`, the bytes after the header, as the header's dtype and shape.
    fn elements(&self, name: &str, data: &[u8]) -> Result<Elements, NpzError> {
        let need = |width: usize| self.check_data_len(name, data, width);
        let elements = match self.descr {
            "<f8" => {
                need(8)?;
                Elements::F64(
                    data.chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                        .collect(),
                )
            }
            "<f4" => {
                need(4)?;
                Elements::F64(
                    data.chunks_exact(4)
                        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")) as f64)
                        .collect(),
                )
            }
            "<i8" => {
                need(8)?;
                Elements::I64(
                    data.chunks_exact(8)
                        .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                        .collect(),
                )
            }
            "<i4" => {
                need(4)?;
                Elements::I64(
                    data.chunks_exact(4)
                        .map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")) as i64)
                        .collect(),
                )
            }
            d if d.starts_with("<U") => Elements::Text(self.text(name, d, data)?),
            other => return Err(bad(name, format!("unsupported dtype {other}"))),
        };
        Ok(elements)
    }

    /// A 0-d unicode string of dtype `descr` (`<U` and its width in characters), UTF-32
    /// padded with NULs.
    fn text(&self, name: &str, descr: &str, data: &[u8]) -> Result<String, NpzError> {
        if !self.shape.is_empty() {
            return Err(bad(name, "only 0-d strings are supported"));
        }
        let width: usize = descr[2..]
            .parse()
            .map_err(|_| bad(name, format!("bad dtype {descr}")))?;
        self.check_data_len(name, data, 4 * width)?;
        data.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .take_while(|&c| c != 0)
            .map(|c| char::from_u32(c).ok_or_else(|| bad(name, "invalid character")))
            .collect()
    }

    /// Refuses `data` unless it holds exactly the shape's elements of `width` bytes.
    fn check_data_len(&self, name: &str, data: &[u8], width: usize) -> Result<(), NpzError> {
        if self.count.checked_mul(width) != Some(data.len()) {
            Err(bad(
                name,
                format!(
                    "holds {} data bytes, shape {:?} of {}-byte elements needs {} (truncated?)",
                    data.len(),
                    self.shape,
                    width,
                    self.count.saturating_mul(width)
                ),
            ))
        } else {
            Ok(())
        }
    }
}

/// The text after `'key':` in a Python dict literal, up to the next top-level comma.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let start = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[start..].trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0usize;
    for (i, c) in rest.char_indices() {
        match c {
            '(' => depth += 1,
            ')' => depth = depth.saturating_sub(1),
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    None
}

/// Writes `arrays` as an uncompressed `.npz` archive.
pub fn write_npz<W: Write + Seek>(
    out: W,
    arrays: &BTreeMap<String, Array>,
) -> Result<(), NpzError> {
    let mut zip = zip::ZipWriter::new(out);
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(false);
    for (name, array) in arrays {
        zip.start_file(format!("{name}.npy"), options)?;
        zip.write_all(&array.to_npy())?;
    }
    zip.finish()?;
    Ok(())
}

/// Largest array file an archive may hold (1 GiB: a 30-minute flight is about 3 MB).
pub const MAX_ENTRY_BYTES: u64 = 1 << 30;

/// Reads every array of an `.npz` archive.
pub fn read_npz<R: Read + Seek>(input: R) -> Result<BTreeMap<String, Array>, NpzError> {
    let mut zip = zip::ZipArchive::new(input)?;
    let mut arrays = BTreeMap::new();
    for i in 0..zip.len() {
        let mut file = zip.by_index(i)?;
        let name = file
            .name()
            .strip_suffix(".npy")
            .unwrap_or(file.name())
            .to_string();
        // The declared size is the file's word: refuse a huge one, and read no more than it.
        if file.size() > MAX_ENTRY_BYTES {
            return Err(bad(
                &name,
                format!(
                    "declares {} bytes, more than the {MAX_ENTRY_BYTES} allowed",
                    file.size()
                ),
            ));
        }
        let mut bytes = Vec::with_capacity(file.size() as usize);
        (&mut file)
            .take(MAX_ENTRY_BYTES + 1)
            .read_to_end(&mut bytes)?;
        if bytes.len() as u64 > MAX_ENTRY_BYTES {
            return Err(bad(&name, "holds more than it declares"));
        }
        arrays.insert(name.clone(), Array::from_npy(&name, &bytes)?);
    }
    Ok(arrays)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    #[test]
    fn arrays_round_trip_through_an_archive() {
        let mut arrays = BTreeMap::new();
        arrays.insert(
            "m".into(),
            Array::f64(vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, -6.5]),
        );
        arrays.insert("t".into(), Array::i64(vec![2], vec![7, -8]));
        arrays.insert("s".into(), Array::text("cable-18cm µ"));
        arrays.insert("e".into(), Array::text(""));
        arrays.insert("x".into(), Array::scalar_f64(f64::NAN));
        let mut buf = Cursor::new(Vec::new());
        write_npz(&mut buf, &arrays).unwrap();
        let back = read_npz(Cursor::new(buf.into_inner())).unwrap();
        assert_eq!(back["m"], arrays["m"]);
        assert_eq!(back["t"], arrays["t"]);
        assert_eq!(back["s"], arrays["s"]);
        assert_eq!(back["e"], arrays["e"]);
        match &back["x"].elements {
            Elements::F64(v) => assert!(v[0].is_nan()),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn npy_headers_are_64_byte_aligned() {
        for a in [
            Array::f64(vec![1000, 3], vec![0.0; 3000]),
            Array::text("abc"),
        ] {
            let bytes = a.to_npy();
            let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
            assert_eq!((10 + header_len) % 64, 0);
            assert_eq!(bytes[10 + header_len - 1], b'\n');
        }
    }

    #[test]
    fn a_truncated_array_is_refused_with_its_name() {
        let mut bytes = Array::f64(vec![4], vec![1.0; 4]).to_npy();
        bytes.truncate(bytes.len() - 3);
        let err = Array::from_npy("state", &bytes).unwrap_err().to_string();
        assert!(err.contains("state") && err.contains("truncated"), "{err}");
    }

    #[test]
    fn a_truncated_archive_is_refused() {
        let mut arrays = BTreeMap::new();
        arrays.insert("m".into(), Array::f64(vec![100], vec![1.0; 100]));
        let mut buf = Cursor::new(Vec::new());
        write_npz(&mut buf, &arrays).unwrap();
        let mut bytes = buf.into_inner();
        bytes.truncate(bytes.len() / 2);
        assert!(read_npz(Cursor::new(bytes)).is_err());
    }
}
