//! Domain values -> proto messages.

use crate::inference::instance::Instance;
use crate::proto;
use crate::store::SkuRecord;

pub fn sku(r: &SkuRecord) -> proto::Sku {
    proto::Sku {
        sku_id: r.sku_id.clone(),
        display_name: r.display_name.clone(),
        patch_count: r.patch_count,
        model_id: r.model_id.clone().unwrap_or_default(),
        create_time: Some(timestamp(r.created_at_ms)),
        update_time: Some(timestamp(r.updated_at_ms)),
    }
}

fn timestamp(ms: i64) -> prost_types::Timestamp {
    prost_types::Timestamp {
        seconds: ms.div_euclid(1000),
        nanos: (ms.rem_euclid(1000) * 1_000_000) as i32,
    }
}

pub fn instance(sku_id: &str, i: &Instance) -> proto::Instance {
    proto::Instance {
        sku_id: sku_id.to_string(),
        score: i.score,
        r#box: Some(proto::Box {
            x: i.bbox[0],
            y: i.bbox[1],
            width: i.bbox[2],
            height: i.bbox[3],
        }),
        mask: Some(proto::Mask {
            height: i.mask.height,
            width: i.mask.width,
            counts: i.mask.to_compressed(),
            area: i.mask.area() as u32,
        }),
        rotated_box: Some(proto::RotatedBox {
            center_x: i.rotated_box.center_x,
            center_y: i.rotated_box.center_y,
            width: i.rotated_box.width,
            height: i.rotated_box.height,
            angle_deg: i.rotated_box.angle_deg,
        }),
    }
}
