//! A SKU's stored embedding: the fused patch tokens (N-to-1 output), the colour palette of its
//! patches and their local features, with the byte format the registry caches (keyed by model id).

use candle_core::{DType, Device, Result, Tensor};

use crate::local_features::Keypoints;
use crate::model::colour_match;

/// Fused patch tokens of one SKU (N-to-1 output), per level `[T_l, d]`, the union colour palette
/// `[C, 3]` of its patches (models with colour match) and each patch photo's SIFT keypoints (for the
/// verification after the network, `inference::verification`). The registry caches it as bytes.
#[derive(Clone, Debug)]
pub struct PatchEmbedding {
    pub levels: Vec<Tensor>,
    pub palette: Option<Tensor>,
    /// One entry per patch photo; empty for embeddings stored before version 3.
    pub local: Vec<Keypoints>,
}

const EMBEDDING_MAGIC: &[u8; 4] = b"SKPE";
/// 2 added the palette, 3 the patches' local features; versions 1 and 2 still load.
pub const EMBEDDING_VERSION: u32 = 3;
/// Guards `from_bytes` against absurd headers before it allocates.
const MAX_LEVELS: usize = 16;
/// RegisterSku's patch limit.
const MAX_LOCAL_PATCHES: usize = 32;
/// More than `SiftConfig::max_keypoints` can give, for any setting a checkpoint may carry.
const MAX_KEYPOINTS: usize = 1 << 16;

impl PatchEmbedding {
    /// `"SKPE"`, version u32, level count u32, then per level `T u32, d u32` and `T*d` f32, then the
    /// palette's row count u32 (0: none) and `rows*3` f32, then the patch count u32 and per patch
    /// its keypoint count u32, `2*n` f32 positions and `128*n` descriptor bytes, all little-endian.
    /// Bit-exact round trip.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(EMBEDDING_MAGIC);
        out.extend_from_slice(&EMBEDDING_VERSION.to_le_bytes());
        out.extend_from_slice(&(self.levels.len() as u32).to_le_bytes());
        for l in &self.levels {
            // A level that is not [T, d] f32 cannot come from embed_patches; encode it flattened.
            let (t, d) = l.dims2().unwrap_or((1, l.elem_count()));
            let data = f32_values(l);
            out.extend_from_slice(&(t as u32).to_le_bytes());
            out.extend_from_slice(&(d as u32).to_le_bytes());
            for v in data {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        let palette = self.palette.as_ref().map(f32_values).unwrap_or_default();
        out.extend_from_slice(&((palette.len() / 3) as u32).to_le_bytes());
        for v in &palette[..palette.len() / 3 * 3] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&(self.local.len() as u32).to_le_bytes());
        for k in &self.local {
            out.extend_from_slice(&(k.xy.len() as u32).to_le_bytes());
            for v in k.xy.iter().flatten() {
                out.extend_from_slice(&v.to_le_bytes());
            }
            for d in &k.descriptors {
                out.extend_from_slice(d);
            }
        }
        out
    }

    pub fn from_bytes(bytes: &[u8], device: &Device) -> Result<Self> {
        let mut r = ByteReader { bytes, pos: 0 };
        if r.take(4)? != EMBEDDING_MAGIC {
            candle_core::bail!("patch embedding: bad magic");
        }
        let version = r.u32()?;
        if !(1..=EMBEDDING_VERSION).contains(&version) {
            candle_core::bail!("patch embedding: unsupported version {version}");
        }
        let n = r.u32()? as usize;
        if n == 0 || n > MAX_LEVELS {
            candle_core::bail!("patch embedding: {n} levels");
        }
        let mut levels = Vec::with_capacity(n);
        for _ in 0..n {
            let t = r.u32()? as usize;
            let d = r.u32()? as usize;
            if t == 0 || d == 0 {
                candle_core::bail!("patch embedding: bad level shape {t}x{d}");
            }
            levels.push(Tensor::from_vec(r.f32s(t, d)?, (t, d), device)?);
        }
        let palette = if version >= 2 {
            match r.u32()? as usize {
                0 => None,
                rows if rows <= colour_match::MAX_PALETTE => {
                    Some(Tensor::from_vec(r.f32s(rows, 3)?, (rows, 3), device)?)
                }
                rows => candle_core::bail!("patch embedding: palette of {rows} colours"),
            }
        } else {
            None
        };
        let local = if version >= 3 {
            let n = r.u32()? as usize;
            if n > MAX_LOCAL_PATCHES {
                candle_core::bail!("patch embedding: local features of {n} patches");
            }
            (0..n).map(|_| r.keypoints()).collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        if r.pos != bytes.len() {
            candle_core::bail!("patch embedding: {} trailing bytes", bytes.len() - r.pos);
        }
        Ok(Self {
            levels,
            palette,
            local,
        })
    }
}

/// All values of `t` as f32, row-major (empty if it cannot be read: nothing embed_patches makes).
fn f32_values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .and_then(|x| x.flatten_all())
        .and_then(|x| x.to_vec1())
        .unwrap_or_default()
}

struct ByteReader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> ByteReader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len());
        match end {
            Some(e) => {
                let s = &self.bytes[self.pos..e];
                self.pos = e;
                Ok(s)
            }
            None => candle_core::bail!("patch embedding: truncated"),
        }
    }

    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn keypoints(&mut self) -> Result<Keypoints> {
        let n = self.u32()? as usize;
        if n > MAX_KEYPOINTS {
            candle_core::bail!("patch embedding: {n} keypoints in a patch");
        }
        let xy = self
            .f32s(n, 2)?
            .chunks_exact(2)
            .map(|c| [c[0], c[1]])
            .collect();
        let descriptors = self
            .take(n * 128)?
            .chunks_exact(128)
            .map(|c| {
                let mut d = [0u8; 128];
                d.copy_from_slice(c);
                d
            })
            .collect();
        Ok(Keypoints { xy, descriptors })
    }

    /// `rows * cols` finite f32s (the size is checked before anything is allocated).
    fn f32s(&mut self, rows: usize, cols: usize) -> Result<Vec<f32>> {
        let len = rows.checked_mul(cols).and_then(|x| x.checked_mul(4));
        let raw = match len {
            Some(len) => self.take(len)?,
            None => candle_core::bail!("patch embedding: bad shape {rows}x{cols}"),
        };
        let data: Vec<f32> = raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if data.iter().any(|v| !v.is_finite()) {
            candle_core::bail!("patch embedding: non-finite value");
        }
        Ok(data)
    }
}
