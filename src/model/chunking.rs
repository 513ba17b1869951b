//! How a large batch is cut into pieces to bound memory, in one place: the sizes and the loop. Each
//! piece's activations are freed before the next starts, so the peak follows the piece, not the batch
//! (docs/ARCHITECTURE.md, "Memory").

use candle_core::Result;

/// Input pixels per trunk call: one 384x384 scene. The trunk's widest tensors (MBConv expansions) grow
/// with the batch and the allocator keeps their pages; its kernels already use every core at one scene.
pub const TRUNK_PIXELS_PER_CALL: usize = 384 * 384;

/// Items per pass of the mask refinement head: its sampled inputs take ~7 MB per item, and a whole
/// batch at once put them all on the server's peak.
pub const REFINE_ITEMS_PER_PASS: usize = 1;

/// Queries per pass of the refinement head's conv stack: its im2col buffer (9 x channels floats per
/// cell) is the head's largest tensor.
pub const REFINE_QUERIES_PER_CONV: usize = 8;

/// `f(start, len)` over `0..n` in consecutive pieces of at most `per` (at least 1) items.
pub fn in_pieces<T>(
    n: usize,
    per: usize,
    mut f: impl FnMut(usize, usize) -> Result<T>,
) -> Result<Vec<T>> {
    let per = per.max(1);
    (0..n)
        .step_by(per)
        .map(|start| f(start, per.min(n - start)))
        .collect()
}
