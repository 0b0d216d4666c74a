//! What the examples share: the bench's semi-transparent TF.
use runcast::transfer::{TransferFunction, Units};

/// The bench's semi-transparent TF with its opacities scaled by `f`.
pub fn semi(f: f64) -> TransferFunction {
    TransferFunction {
        name: String::new(),
        units: Units::Relative,
        opacity: vec![
            [0.0, 0.0],
            [0.08, 0.0],
            [0.3, 0.02 * f],
            [0.6, 0.06 * f],
            [1.0, 0.12 * f],
        ],
        color: vec![[0.0, 0.9, 0.4, 0.2], [1.0, 1.0, 1.0, 1.0]],
        shading: None,
    }
}
