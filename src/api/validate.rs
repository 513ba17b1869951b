//! Request validation: limits a WMS can rely on, checked before any work or storage.

use super::error::ApiError;

pub const MAX_SKU_ID_LEN: usize = 128;
pub const MAX_PATCHES: usize = 32;
pub const MAX_SKUS_PER_SEGMENT: usize = 16;
pub const MIN_PATCH_SIDE: u32 = 8;
pub const MAX_DISPLAY_NAME_LEN: usize = 256;
pub const MAX_PAGE_SIZE: u32 = 1000;
pub const DEFAULT_PAGE_SIZE: u32 = 100;

/// 1-128 characters of `[A-Za-z0-9._:/-]`.
pub fn sku_id(field: &str, id: &str) -> Result<(), ApiError> {
    if id.is_empty() {
        return Err(ApiError::invalid(format!(
            "{field} is empty; give a SKU id of 1-{MAX_SKU_ID_LEN} characters"
        )));
    }
    if id.len() > MAX_SKU_ID_LEN {
        return Err(ApiError::invalid(format!(
            "{field} is {} characters long; the limit is {MAX_SKU_ID_LEN}",
            id.chars().count()
        )));
    }
    if let Some(bad) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || "._:/-".contains(*c)))
    {
        return Err(ApiError::invalid(format!(
            "{field} {:?} contains {bad:?}; allowed characters are A-Z a-z 0-9 . _ : / -",
            truncate(id)
        )));
    }
    Ok(())
}

/// The SKU ids of a Segment call: 1..=16, each valid, no duplicates.
pub fn segment_sku_ids(ids: &[String]) -> Result<(), ApiError> {
    if ids.is_empty() {
        return Err(ApiError::invalid(
            "sku_ids is empty; name 1-16 registered SKUs to look for",
        ));
    }
    if ids.len() > MAX_SKUS_PER_SEGMENT {
        return Err(ApiError::invalid(format!(
            "sku_ids has {} entries; at most {MAX_SKUS_PER_SEGMENT} SKUs per call",
            ids.len()
        )));
    }
    let mut seen = std::collections::HashSet::new();
    for (i, id) in ids.iter().enumerate() {
        sku_id(&format!("sku_ids[{i}]"), id)?;
        if !seen.insert(id.as_str()) {
            return Err(ApiError::invalid(format!(
                "sku_ids[{i}] {id:?} is a duplicate; list each SKU once"
            )));
        }
    }
    Ok(())
}

pub fn patch_count(field: &str, n: usize, min: usize) -> Result<(), ApiError> {
    if n < min {
        return Err(ApiError::invalid(format!(
            "{field} is empty; send 1-{MAX_PATCHES} PNG or JPEG photos of the SKU"
        )));
    }
    if n > MAX_PATCHES {
        return Err(ApiError::invalid(format!(
            "{field} has {n} images; at most {MAX_PATCHES} per SKU"
        )));
    }
    Ok(())
}

pub fn display_name(name: &str) -> Result<(), ApiError> {
    if name.len() > MAX_DISPLAY_NAME_LEN {
        return Err(ApiError::invalid(format!(
            "display_name is over {MAX_DISPLAY_NAME_LEN} bytes"
        )));
    }
    if name.chars().any(|c| c.is_control()) {
        return Err(ApiError::invalid(
            "display_name contains control characters",
        ));
    }
    Ok(())
}

/// `score_threshold`: 0 means the server default (`None`); otherwise in (0, 1].
pub fn score_threshold(t: f32) -> Result<Option<f32>, ApiError> {
    if !t.is_finite() || !(0.0..=1.0).contains(&t) {
        return Err(ApiError::invalid(format!(
            "score_threshold {t} is outside [0, 1]"
        )));
    }
    Ok((t != 0.0).then_some(t))
}

pub fn page_size(n: u32) -> Result<u32, ApiError> {
    match n {
        0 => Ok(DEFAULT_PAGE_SIZE),
        n if n > MAX_PAGE_SIZE => Err(ApiError::invalid(format!(
            "page_size {n} is over {MAX_PAGE_SIZE}"
        ))),
        n => Ok(n),
    }
}

/// Page tokens are opaque to clients: the hex of the last sku_id returned.
pub fn encode_page_token(last_sku_id: &str) -> String {
    hex::encode(last_sku_id)
}

pub fn decode_page_token(token: &str) -> Result<Option<String>, ApiError> {
    if token.is_empty() {
        return Ok(None);
    }
    let bad = || {
        ApiError::invalid(
            "page_token is not one this server returned; start again with an empty page_token",
        )
    };
    let bytes = hex::decode(token).map_err(|_| bad())?;
    let id = String::from_utf8(bytes).map_err(|_| bad())?;
    sku_id("page_token", &id).map_err(|_| bad())?;
    Ok(Some(id))
}

fn truncate(s: &str) -> String {
    s.chars().take(40).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sku_ids() {
        assert!(sku_id("f", "ACME-123/red:L_2.0").is_ok());
        assert!(sku_id("f", "").is_err());
        assert!(sku_id("f", &"a".repeat(129)).is_err());
        assert!(sku_id("f", &"a".repeat(128)).is_ok());
        for bad in ["a b", "a\n", "é", "a*b", "a#"] {
            assert!(sku_id("f", bad).is_err(), "{bad:?}");
        }
        assert!(segment_sku_ids(&[]).is_err());
        assert!(segment_sku_ids(&["a".into(), "a".into()]).is_err());
        assert!(segment_sku_ids(&(0..17).map(|i| i.to_string()).collect::<Vec<_>>()).is_err());
        assert!(segment_sku_ids(&(0..16).map(|i| i.to_string()).collect::<Vec<_>>()).is_ok());
    }

    #[test]
    fn thresholds_and_tokens() {
        assert_eq!(score_threshold(0.0).unwrap(), None);
        assert_eq!(score_threshold(0.7).unwrap(), Some(0.7));
        for bad in [f32::NAN, -0.1, 1.5, f32::INFINITY] {
            assert!(score_threshold(bad).is_err());
        }
        let t = encode_page_token("sku-9");
        assert_eq!(decode_page_token(&t).unwrap().as_deref(), Some("sku-9"));
        assert!(decode_page_token("zz").is_err());
        assert_eq!(decode_page_token("").unwrap(), None);
    }
}
