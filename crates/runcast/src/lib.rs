//! # runcast — interactive transfer-function design from compressed sample runs
//!
//! The pipeline, in the order data flows through it:
//!
//! 1. [`Volume`] — a grid of scalars as read ([`io::open`] for files, [`phantom`] for built-in
//!    analytic volumes), with its spacing and the integer [`Domain`] its samples quantise to.
//! 2. [`Camera`] → [`View`] — an orbit camera set up for the volume; one [`Ray`] per pixel.
//! 3. [`Sampler`] — clips each ray to the volume box and samples it at a fixed step on a global
//!    lattice ([`Span`]), trilinearly; gradients by central differences for shading.
//! 4. [`TransferFunction`] → [`Lut`] — piecewise-linear opacity and colour in data units,
//!    rasterised over the domain as premultiplied RGBA with opacity correction for the step.
//! 5. [`compositor`] — front-to-back compositing with early ray termination. The
//!    [`DirectRenderer`] does steps 3–5 for every frame; it is the reference and the baseline.
//! 6. [`Image`] — premultiplied RGBA, written as PNG.
//!
//! The paper's engine (the run codec and the per-view run cache) sits between 3 and 5: see the
//! [`codec`] and [`runimage`] modules. [`engine::Engine`] re-renders a
//! [`runimage::RunImage`] for each new [`Lut`] with one of four strategies; the default,
//! `exact`, flattens the runs once into cached pieces and per-ray chunk composites (a private
//! module), and [`modes`] builds the other compositing modes on the same engine.

pub mod camera;
pub mod codec;
pub mod compositor;
pub mod engine;
mod error;
mod exact;
pub mod image;
pub mod io;
pub mod modes;
pub mod phantom;
pub mod runimage;
pub mod sampler;
pub mod shading;
pub mod tfimport;
pub mod transfer;
pub mod volume;

pub use camera::{Camera, Projection, Ray, View};
pub use compositor::{Accum, DirectRenderer, RenderSettings, Stop};
pub use error::{Error, Result};
pub use image::Image;
pub use sampler::{Sampler, Span};
pub use shading::Lighting;
pub use transfer::{Lut, LutContext, TransferFunction};
pub use volume::{Domain, ScalarType, Scalars, Volume};
