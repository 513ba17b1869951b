//! The registry export file, format version 1: what rebuilding a registry on either backend needs,
//! written and read one SKU at a time, sealed by a SHA-256.
//!
//! ```text
//! "skupatch registry export\n"          magic, 25 bytes
//! frame 'H'  JSON Header                format_version, created_at(_ms), skupatch_version, source
//! per SKU, ascending sku_id (byte order, as both backends list them):
//!   frame 'S'  JSON SkuMeta             sku_id, display_name, created_at_ms, updated_at_ms, patches
//!   frame 'P'  encoded image bytes      SkuMeta.patches of them, in the SKU's order
//! frame 'E'  JSON Totals                sku_count, patch_count, patch_bytes
//! frame 'C'  32 bytes                   SHA-256 of every byte before this frame
//! ```
//!
//! A frame is a tag byte, the payload's length (u32, big-endian) and the payload. The totals come
//! last because a live registry's count is known only once the export has read it. Readers ignore
//! JSON fields they do not know, so fields can be added within version 1; anything an older reader
//! could not safely ignore takes a new `format_version`, which older readers refuse by name.

use std::io::{self, BufReader, Read, Write};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub const MAGIC: &[u8; 25] = b"skupatch registry export\n";
pub const FORMAT_VERSION: u32 = 1;

const TAG_HEADER: u8 = b'H';
const TAG_SKU: u8 = b'S';
const TAG_PATCH: u8 = b'P';
const TAG_END: u8 = b'E';
const TAG_CHECKSUM: u8 = b'C';

/// Largest JSON record read: far above any real one, so a damaged length cannot make the reader
/// allocate gigabytes.
const MAX_JSON_LEN: u32 = 1 << 20;
/// Largest patch read: above anything the service accepts (a whole RegisterSku message is at most
/// `--max-message-mb`, 32 MiB by default).
const MAX_PATCH_LEN: u32 = 256 << 20;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    pub format_version: u32,
    /// RFC 3339, UTC: for people; `created_at_ms` for programs.
    pub created_at: String,
    pub created_at_ms: i64,
    pub skupatch_version: String,
    /// Backend exported from: `sqlite` or `postgres` (information only; either imports into either).
    pub source: String,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SkuMeta {
    pub sku_id: String,
    pub display_name: String,
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
    /// Patch frames that follow.
    pub patches: u32,
}

/// One SKU with its patches, as exported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkuEntry {
    pub meta: SkuMeta,
    pub patches: Vec<Vec<u8>>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Totals {
    pub sku_count: u64,
    pub patch_count: u64,
    /// Encoded image bytes of all patches.
    pub patch_bytes: u64,
}

impl Totals {
    fn add(&mut self, entry: &SkuEntry) {
        self.sku_count += 1;
        self.patch_count += entry.patches.len() as u64;
        self.patch_bytes += entry.patches.iter().map(|p| p.len() as u64).sum::<u64>();
    }
}

/// Why a file cannot be read as an export. Shown after the file's name.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("cannot be read: {0}")]
    Io(#[from] io::Error),
    #[error(
        "is not a skupatch registry export (it does not begin with \"skupatch registry export\")"
    )]
    NotAnExport,
    #[error(
        "is export format version {found}, written by a newer skupatch; this one reads version \
         {FORMAT_VERSION}"
    )]
    NewerVersion { found: u32 },
    #[error(
        "ends after {skus} complete SKUs, before the export's end record: the file is truncated \
         (an export that did not finish, or an incomplete copy) or damaged"
    )]
    Truncated { skus: u64 },
    #[error("is damaged at byte {offset}: {what}")]
    Corrupt { offset: u64, what: String },
    #[error(
        "fails its SHA-256 check (recorded {recorded}, content hashes to {actual}): it was altered \
         or damaged after it was written"
    )]
    Checksum { recorded: String, actual: String },
}

/// Writes an export; the caller feeds SKUs in ascending id order.
pub struct Writer<W: Write> {
    out: W,
    hasher: Sha256,
    totals: Totals,
    last_id: Option<String>,
}

impl<W: Write> Writer<W> {
    /// Writes the magic and the header.
    pub fn new(out: W, header: &Header) -> io::Result<Self> {
        let mut w = Self {
            out,
            hasher: Sha256::new(),
            totals: Totals::default(),
            last_id: None,
        };
        w.write_hashed(MAGIC)?;
        w.frame(TAG_HEADER, &to_json(header)?)?;
        Ok(w)
    }

    pub fn write_sku(&mut self, entry: &SkuEntry) -> io::Result<()> {
        let ascending = self
            .last_id
            .as_deref()
            .is_none_or(|last| entry.meta.sku_id.as_str() > last);
        if !ascending || entry.meta.patches as usize != entry.patches.len() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "SKU {}: ids must ascend and `patches` must count the patch frames",
                    entry.meta.sku_id
                ),
            ));
        }
        self.frame(TAG_SKU, &to_json(&entry.meta)?)?;
        for patch in &entry.patches {
            self.frame(TAG_PATCH, patch)?;
        }
        self.totals.add(entry);
        self.last_id = Some(entry.meta.sku_id.clone());
        Ok(())
    }

    /// Writes the totals and the checksum; returns the output (not flushed to disk), the totals and
    /// the SHA-256.
    pub fn finish(mut self) -> io::Result<(W, Totals, [u8; 32])> {
        let totals = self.totals;
        self.frame(TAG_END, &to_json(&totals)?)?;
        let sha: [u8; 32] = self.hasher.finalize_reset().into();
        self.out.write_all(&[TAG_CHECKSUM])?;
        self.out.write_all(&32u32.to_be_bytes())?;
        self.out.write_all(&sha)?;
        self.out.flush()?;
        Ok((self.out, totals, sha))
    }

    fn frame(&mut self, tag: u8, payload: &[u8]) -> io::Result<()> {
        let len = u32::try_from(payload.len())
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "record over 4 GiB"))?;
        self.write_hashed(&[tag])?;
        self.write_hashed(&len.to_be_bytes())?;
        self.write_hashed(payload)
    }

    fn write_hashed(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.hasher.update(bytes);
        self.out.write_all(bytes)
    }
}

fn to_json<T: Serialize>(value: &T) -> io::Result<Vec<u8>> {
    serde_json::to_vec(value).map_err(io::Error::other)
}

/// Reads an export SKU by SKU, checking its structure as it goes; the checksum and the totals are
/// checked when the end is reached, so an entry is trustworthy only once `next_sku` has returned
/// `Ok(None)`.
pub struct Reader<R: Read> {
    inp: BufReader<R>,
    hasher: Sha256,
    /// Bytes consumed so far (for error positions).
    offset: u64,
    header: Header,
    counted: Totals,
    last_id: Option<String>,
    sha: Option<[u8; 32]>,
}

impl<R: Read> Reader<R> {
    /// Reads the magic and the header.
    pub fn new(inp: R) -> Result<Self, FormatError> {
        let mut inp = BufReader::with_capacity(1 << 20, inp);
        let mut magic = Vec::with_capacity(MAGIC.len());
        (&mut inp)
            .take(MAGIC.len() as u64)
            .read_to_end(&mut magic)?;
        if magic.as_slice() != MAGIC {
            let cut_short = !magic.is_empty() && MAGIC.starts_with(&magic);
            return Err(if cut_short {
                FormatError::Truncated { skus: 0 }
            } else {
                FormatError::NotAnExport
            });
        }
        let mut r = Self {
            inp,
            hasher: Sha256::new(),
            offset: MAGIC.len() as u64,
            header: Header {
                format_version: 0,
                created_at: String::new(),
                created_at_ms: 0,
                skupatch_version: String::new(),
                source: String::new(),
            },
            counted: Totals::default(),
            last_id: None,
            sha: None,
        };
        r.hasher.update(MAGIC);
        let at = r.offset;
        let header: Header = match r.next_frame()? {
            Some((TAG_HEADER, payload)) => r.json(at, "header", &payload)?,
            Some(_) => return Err(r.corrupt(at, "the header record is missing")),
            None => return Err(r.truncated()),
        };
        if header.format_version > FORMAT_VERSION {
            return Err(FormatError::NewerVersion {
                found: header.format_version,
            });
        }
        r.header = header;
        Ok(r)
    }

    pub fn header(&self) -> &Header {
        &self.header
    }

    /// What has been read so far (everything, once `next_sku` returned `Ok(None)`).
    pub fn totals(&self) -> Totals {
        self.counted
    }

    /// The verified SHA-256, once the end has been reached.
    pub fn sha256(&self) -> Option<[u8; 32]> {
        self.sha
    }

    /// The next SKU, or `None` at the verified end of the file.
    pub fn next_sku(&mut self) -> Result<Option<SkuEntry>, FormatError> {
        if self.sha.is_some() {
            return Ok(None);
        }
        let at = self.offset;
        match self.next_frame()? {
            Some((TAG_SKU, payload)) => {
                let meta: SkuMeta = self.json(at, "SKU record", &payload)?;
                self.check_order(at, &meta.sku_id)?;
                let mut patches = Vec::with_capacity((meta.patches as usize).min(64));
                for i in 0..meta.patches {
                    let at = self.offset;
                    match self.next_frame()? {
                        Some((TAG_PATCH, data)) => patches.push(data),
                        None => return Err(self.truncated()),
                        Some(_) => {
                            let what = format!(
                                "SKU {} should have {} patches, patch {} is missing",
                                meta.sku_id,
                                meta.patches,
                                i + 1
                            );
                            return Err(self.corrupt(at, &what));
                        }
                    }
                }
                let entry = SkuEntry { meta, patches };
                self.counted.add(&entry);
                self.last_id = Some(entry.meta.sku_id.clone());
                Ok(Some(entry))
            }
            Some((TAG_END, payload)) => {
                let recorded: Totals = self.json(at, "end record", &payload)?;
                self.finish(recorded)?;
                Ok(None)
            }
            Some((tag, _)) => Err(self.corrupt(at, &format!("unexpected record {tag:#04x}"))),
            None => Err(FormatError::Truncated {
                skus: self.counted.sku_count,
            }),
        }
    }

    /// After the end record: the checksum frame, then nothing.
    fn finish(&mut self, recorded: Totals) -> Result<(), FormatError> {
        let actual: [u8; 32] = self.hasher.clone().finalize().into();
        let at = self.offset;
        let mut tag = [0u8; 1];
        if self.inp.read(&mut tag)? == 0 {
            return Err(self.truncated());
        }
        self.offset += 1;
        if tag[0] != TAG_CHECKSUM {
            return Err(self.corrupt(at, "the checksum record is missing after the end record"));
        }
        let mut frame = [0u8; 36];
        self.read_raw(&mut frame)?;
        if frame[..4] != 32u32.to_be_bytes() {
            return Err(self.corrupt(at, "the checksum record is not 32 bytes"));
        }
        if frame[4..] != actual {
            return Err(FormatError::Checksum {
                recorded: hex::encode(&frame[4..]),
                actual: hex::encode(actual),
            });
        }
        if recorded != self.counted {
            let what = format!(
                "the end record says {recorded:?}, the file holds {:?}",
                self.counted
            );
            return Err(self.corrupt(at, &what));
        }
        if self.inp.read(&mut tag)? != 0 {
            return Err(self.corrupt(self.offset, "data follows the checksum"));
        }
        self.sha = Some(actual);
        Ok(())
    }

    /// (tag, payload) of the next hashed frame; None at the end of the input.
    fn next_frame(&mut self) -> Result<Option<(u8, Vec<u8>)>, FormatError> {
        let at = self.offset;
        let mut tag = [0u8; 1];
        if self.inp.read(&mut tag)? == 0 {
            return Ok(None);
        }
        self.offset += 1;
        let mut len = [0u8; 4];
        self.read_raw(&mut len)?;
        self.hasher.update(tag);
        self.hasher.update(len);
        let len = u32::from_be_bytes(len);
        let max = if tag[0] == TAG_PATCH {
            MAX_PATCH_LEN
        } else {
            MAX_JSON_LEN
        };
        if len > max {
            let what = format!("a record claims {len} bytes, over the limit of {max}");
            return Err(self.corrupt(at, &what));
        }
        // Grows with the bytes actually there: a damaged length runs into the end of the file,
        // not into a huge allocation.
        let mut payload = Vec::new();
        (&mut self.inp)
            .take(u64::from(len))
            .read_to_end(&mut payload)?;
        self.offset += payload.len() as u64;
        if payload.len() != len as usize {
            return Err(self.truncated());
        }
        self.hasher.update(&payload);
        Ok(Some((tag[0], payload)))
    }

    fn read_raw(&mut self, buf: &mut [u8]) -> Result<(), FormatError> {
        match self.inp.read_exact(buf) {
            Ok(()) => {
                self.offset += buf.len() as u64;
                Ok(())
            }
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => Err(self.truncated()),
            Err(e) => Err(e.into()),
        }
    }

    fn check_order(&self, at: u64, sku_id: &str) -> Result<(), FormatError> {
        match &self.last_id {
            Some(last) if sku_id <= last.as_str() => {
                let what = format!("SKU {sku_id:?} follows {last:?}: ids must ascend, each once");
                Err(self.corrupt(at, &what))
            }
            _ => Ok(()),
        }
    }

    fn json<T: for<'de> Deserialize<'de>>(
        &self,
        at: u64,
        what: &str,
        payload: &[u8],
    ) -> Result<T, FormatError> {
        serde_json::from_slice(payload)
            .map_err(|e| self.corrupt(at, &format!("the {what} is not valid: {e}")))
    }

    fn truncated(&self) -> FormatError {
        FormatError::Truncated {
            skus: self.counted.sku_count,
        }
    }

    fn corrupt(&self, offset: u64, what: &str) -> FormatError {
        FormatError::Corrupt {
            offset,
            what: what.to_owned(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            format_version: FORMAT_VERSION,
            created_at: "2025-01-01T00:00:00Z".into(),
            created_at_ms: 1_735_689_600_000,
            skupatch_version: "test".into(),
            source: "sqlite".into(),
        }
    }

    fn entry(id: &str, patches: &[&[u8]]) -> SkuEntry {
        SkuEntry {
            meta: SkuMeta {
                sku_id: id.into(),
                display_name: format!("name of {id}"),
                created_at_ms: 1,
                updated_at_ms: 2,
                patches: patches.len() as u32,
            },
            patches: patches.iter().map(|p| p.to_vec()).collect(),
        }
    }

    fn file(entries: &[SkuEntry]) -> Vec<u8> {
        let mut w = Writer::new(Vec::new(), &header()).unwrap();
        for e in entries {
            w.write_sku(e).unwrap();
        }
        w.finish().unwrap().0
    }

    fn read_all(bytes: &[u8]) -> Result<Vec<SkuEntry>, FormatError> {
        let mut r = Reader::new(bytes)?;
        let mut out = Vec::new();
        while let Some(e) = r.next_sku()? {
            out.push(e);
        }
        Ok(out)
    }

    #[test]
    fn round_trip() {
        let entries = [entry("A", &[b"one", b"two"]), entry("B", &[])];
        let bytes = file(&entries);
        assert!(bytes.starts_with(MAGIC));
        let mut r = Reader::new(bytes.as_slice()).unwrap();
        assert_eq!(r.header(), &header());
        assert_eq!(r.next_sku().unwrap().as_ref(), Some(&entries[0]));
        assert_eq!(r.next_sku().unwrap().as_ref(), Some(&entries[1]));
        assert_eq!(r.next_sku().unwrap(), None);
        let sha: [u8; 32] = Sha256::digest(&bytes[..bytes.len() - 37]).into();
        assert_eq!(r.sha256(), Some(sha));
        assert_eq!(r.totals().patch_bytes, 6);
    }

    #[test]
    fn every_truncation_is_refused() {
        let bytes = file(&[entry("A", &[b"patch"]), entry("B", &[b"x", b"y"])]);
        for len in 0..bytes.len() {
            let err = read_all(&bytes[..len]).unwrap_err();
            assert!(
                matches!(
                    err,
                    FormatError::Truncated { .. } | FormatError::NotAnExport
                ),
                "{len}: {err}"
            );
        }
    }

    #[test]
    fn every_flipped_byte_is_refused() {
        let bytes = file(&[entry("A", &[b"patch"]), entry("B", &[b"x", b"y"])]);
        for i in 0..bytes.len() {
            let mut bad = bytes.clone();
            bad[i] ^= 0x20;
            assert!(read_all(&bad).is_err(), "flip at {i} was accepted");
        }
    }

    #[test]
    fn out_of_order_ids_newer_versions_and_trailing_bytes_are_refused() {
        let mut w = Writer::new(Vec::new(), &header()).unwrap();
        w.write_sku(&entry("B", &[b"x"])).unwrap();
        assert!(w.write_sku(&entry("A", &[b"x"])).is_err());
        assert!(w.write_sku(&entry("B", &[b"x"])).is_err());

        let newer = Header {
            format_version: FORMAT_VERSION + 1,
            ..header()
        };
        let bytes = Writer::new(Vec::new(), &newer).unwrap().finish().unwrap().0;
        assert!(matches!(
            Reader::new(bytes.as_slice()),
            Err(FormatError::NewerVersion { found: 2 })
        ));

        let mut bytes = file(&[entry("A", &[b"x"])]);
        bytes.push(0);
        let err = read_all(&bytes).unwrap_err();
        assert!(
            err.to_string().contains("data follows the checksum"),
            "{err}"
        );
        assert!(matches!(
            read_all(b"PK\x03\x04 a zip file"),
            Err(FormatError::NotAnExport)
        ));
    }
}
