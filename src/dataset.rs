//! The dataset format shared by `synth` (writes), `train` and `eval` (read): COCO instances JSON plus a
//! folder of patch photos per SKU. It is also how a user brings their own data:
//!
//! ```text
//! DIR/annotations.json        COCO: images, annotations (RLE masks, bbox xywh px, area, iscrowd), categories
//! DIR/images/<file_name>      scene images named by images[].file_name
//! DIR/patches/<sku_id>/*.png  photos of one item of each SKU (categories[].name is the sku_id)
//! ```
//! Extra fields: `images[].difficulty` ("easy" | "hard"), optional.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CocoImage {
    pub id: u64,
    pub file_name: String,
    pub width: u32,
    pub height: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub difficulty: Option<String>,
}

/// COCO compressed RLE as it appears in JSON: `{"size": [h, w], "counts": "..."}`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CocoRle {
    pub size: [u32; 2],
    pub counts: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CocoAnnotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    pub segmentation: CocoRle,
    /// xywh in pixels.
    pub bbox: [f32; 4],
    pub area: f32,
    #[serde(default)]
    pub iscrowd: u8,
    /// Visible share of the item (its mask over the pixels it would cover with nothing on top), as
    /// the shared dev set writes it; `synth` writes it, other datasets may not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub visible_fraction: Option<f32>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CocoCategory {
    pub id: u64,
    /// The SKU id; also the folder name under `patches/`.
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub supercategory: Option<String>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct CocoDataset {
    pub images: Vec<CocoImage>,
    pub annotations: Vec<CocoAnnotation>,
    pub categories: Vec<CocoCategory>,
}

/// One prediction in COCO results format (what pycocotools' `loadRes` reads).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CocoDetection {
    pub image_id: u64,
    pub category_id: u64,
    pub segmentation: CocoRle,
    pub bbox: [f32; 4],
    pub score: f32,
}

impl CocoDataset {
    pub fn load_json(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing COCO json {}", path.display()))
    }

    pub fn save_json(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string(self)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
    }

    /// Annotations grouped by image id.
    pub fn annotations_by_image(&self) -> BTreeMap<u64, Vec<&CocoAnnotation>> {
        let mut map: BTreeMap<u64, Vec<&CocoAnnotation>> = BTreeMap::new();
        for a in &self.annotations {
            map.entry(a.image_id).or_default().push(a);
        }
        map
    }
}

/// A dataset directory in the layout above.
#[derive(Debug, Clone)]
pub struct DatasetDir {
    pub root: PathBuf,
    pub coco: CocoDataset,
}

impl DatasetDir {
    pub const ANNOTATIONS: &'static str = "annotations.json";

    pub fn open(root: &Path) -> Result<Self> {
        let coco = CocoDataset::load_json(&root.join(Self::ANNOTATIONS))?;
        Ok(Self {
            root: root.to_path_buf(),
            coco,
        })
    }

    pub fn image_path(&self, image: &CocoImage) -> PathBuf {
        self.root.join("images").join(&image.file_name)
    }

    /// Patch files of one SKU, sorted by file name so "the first N patches" is reproducible.
    pub fn patch_paths(&self, sku_id: &str) -> Result<Vec<PathBuf>> {
        list_images(&self.root.join("patches").join(sku_id))
    }
}

/// PNG/JPEG files directly in `dir`, sorted by name.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("listing images in {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            matches!(
                p.extension()
                    .and_then(|e| e.to_str())
                    .map(|e| e.to_ascii_lowercase())
                    .as_deref(),
                Some("png" | "jpg" | "jpeg")
            )
        })
        .collect();
    paths.sort();
    Ok(paths)
}
