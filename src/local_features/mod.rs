//! Local image features: SIFT keypoints and descriptors (after Lowe 2004),
//! brute-force matching with the ratio test, and RANSAC homography fitting.
//!
//! Everything is plain single-threaded `std` Rust; the three modules do not
//! depend on each other (RANSAC and the tests draw from `rng`).

pub mod homography;
pub mod matching;
pub(crate) mod rng;
pub mod sift;

pub use homography::ransac_homography;
pub use matching::ratio_matches;
pub use sift::{detect_and_describe, GreyImage, Keypoints, SiftConfig};
