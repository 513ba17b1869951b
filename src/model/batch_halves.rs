//! A batch runs as two halves side by side (`rayon::join`). Items of two or more scenes split by scene:
//! each half is a whole forward pass over its own scenes and items. Items of one scene (the SKUs of a
//! bin) split by item after the scene's trunk and pyramid ran once: each half is the SKU-conditioned
//! rest of the network over its items.
//!
//! Why: past the trunk the network is hundreds of small ops, and one pass keeps fewer than 2 cores
//! busy; two halves, each on its own core, are faster than one batch split op by op, and two trunk
//! passes side by side beat two in a row (docs/ARCHITECTURE.md). Every scene still goes through the
//! trunk once.

use std::ops::Range;

use candle_core::{Device, Result, Tensor};

use crate::model::predictions::Predictions;

/// One half: which scenes it holds (indices into the batch's scenes), which items (indices into the
/// batch's items, in order), and each item's scene within the half.
#[derive(Debug, PartialEq)]
pub struct Half {
    pub scenes: Vec<usize>,
    pub items: Vec<usize>,
    pub scene_of: Vec<usize>,
}

/// Items `0..n` as two consecutive halves (the first takes the odd one), or None for fewer than two.
pub fn by_item(n: usize) -> Option<[Range<usize>; 2]> {
    (n >= 2).then(|| {
        let mid = n.div_ceil(2);
        [0..mid, mid..n]
    })
}

/// Splits items (`scene_of[i]`: item i's scene among `n_scenes`) into two halves of whole scenes,
/// balanced by item count (scenes in order; the first half takes scenes until it holds at least half
/// of the items). None when the items look at fewer than two scenes.
pub fn by_scene(scene_of: &[usize], n_scenes: usize) -> Option<[Half; 2]> {
    let mut count = vec![0usize; n_scenes];
    for &s in scene_of {
        *count.get_mut(s)? += 1;
    }
    let used: Vec<usize> = (0..n_scenes).filter(|&s| count[s] > 0).collect();
    if used.len() < 2 {
        return None;
    }
    let mut first = vec![false; n_scenes];
    let mut taken = 0;
    for &s in &used[..used.len() - 1] {
        if 2 * taken >= scene_of.len() {
            break;
        }
        first[s] = true;
        taken += count[s];
    }
    let half = |want: bool| -> Half {
        let scenes: Vec<usize> = used.iter().copied().filter(|&s| first[s] == want).collect();
        let items: Vec<usize> = (0..scene_of.len())
            .filter(|&i| first[scene_of[i]] == want)
            .collect();
        let local = |s: usize| scenes.iter().position(|&t| t == s).unwrap_or(0);
        let scene_of = items.iter().map(|&i| local(scene_of[i])).collect();
        Half {
            scenes,
            items,
            scene_of,
        }
    };
    Some([half(true), half(false)])
}

/// The halves' predictions as one batch in the original item order.
pub fn join(halves: &[Half; 2], parts: [Predictions; 2], device: &Device) -> Result<Predictions> {
    let order: Vec<usize> = halves
        .iter()
        .flat_map(|h| h.items.iter().copied())
        .collect();
    let joined = Predictions::cat(&[&parts[0], &parts[1]])?;
    if order.iter().enumerate().all(|(k, &i)| k == i) {
        return Ok(joined);
    }
    // Position of original item i in the concatenation.
    let mut pos = vec![0u32; order.len()];
    for (k, &i) in order.iter().enumerate() {
        pos[i] = k as u32;
    }
    joined.gather(&Tensor::from_vec(pos, order.len(), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn item_halves_cover_the_items_in_order() {
        assert_eq!(by_item(0), None);
        assert_eq!(by_item(1), None);
        assert_eq!(by_item(2), Some([0..1, 1..2]));
        assert_eq!(by_item(5), Some([0..3, 3..5]));
    }

    #[test]
    fn halves_keep_scenes_whole_and_balance_items() {
        // One scene (or none): nothing to split.
        assert!(by_scene(&[0, 0, 0], 1).is_none());
        assert!(by_scene(&[], 2).is_none());
        // Out-of-range scene index: refused, not a panic.
        assert!(by_scene(&[0, 5], 2).is_none());
        // Four scenes, one item each: two and two.
        let [a, b] = by_scene(&[0, 1, 2, 3], 4).unwrap();
        assert_eq!(
            (a.scenes, a.items, a.scene_of),
            (vec![0, 1], vec![0, 1], vec![0, 1])
        );
        assert_eq!(
            (b.scenes, b.items, b.scene_of),
            (vec![2, 3], vec![2, 3], vec![0, 1])
        );
        // Interleaved items: scene 0 has three SKUs, scenes 1 and 2 one each.
        let [a, b] = by_scene(&[1, 0, 2, 0, 0], 3).unwrap();
        assert_eq!(
            (a.scenes, a.items, a.scene_of),
            (vec![0], vec![1, 3, 4], vec![0, 0, 0])
        );
        assert_eq!(
            (b.scenes, b.items, b.scene_of),
            (vec![1, 2], vec![0, 2], vec![0, 1])
        );
        // An unused scene is skipped; the last used scene always goes to the second half.
        let [a, b] = by_scene(&[2, 2, 0], 3).unwrap();
        assert_eq!((a.scenes, a.items), (vec![0], vec![2]));
        assert_eq!(
            (b.scenes, b.items, b.scene_of),
            (vec![2], vec![0, 1], vec![0, 0])
        );
    }
}
