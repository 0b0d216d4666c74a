//! Rendered images: premultiplied RGBA in f32, converted to 8 bits and PNG at the edge.

use crate::error::{Error, Result};
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    /// Premultiplied RGBA, row-major, top row first.
    pub pixels: Vec<[f32; 4]>,
}

impl Image {
    pub fn new(width: u32, height: u32) -> Self {
        Image {
            width,
            height,
            pixels: vec![[0.0; 4]; width as usize * height as usize],
        }
    }

    /// 8-bit RGBA composited over an opaque background colour.
    pub fn to_rgba8(&self, background: [f32; 3]) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.pixels.len() * 4);
        for p in &self.pixels {
            let t = 1.0 - p[3];
            for c in 0..3 {
                out.push(to_u8(p[c] + t * background[c]));
            }
            out.push(255);
        }
        out
    }

    /// 8-bit RGBA with the image's own opacity as alpha (straight, not premultiplied, as PNG
    /// keeps it): for pictures to lay over something else.
    pub fn to_rgba8_transparent(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.pixels.len() * 4);
        for p in &self.pixels {
            let a = p[3].clamp(0.0, 1.0);
            for &c in &p[..3] {
                out.push(if a > 0.0 { to_u8(c / a) } else { 0 });
            }
            out.push(to_u8(a));
        }
        out
    }

    /// PNG bytes; `fast` picks the quickest compression (for live frames).
    pub fn encode_png(&self, background: [f32; 3], fast: bool) -> Result<Vec<u8>> {
        encode_png_rgba8(&self.to_rgba8(background), self.width, self.height, fast)
    }

    /// Writes a PNG next to its final name and renames it into place, so a crash never leaves a
    /// half-written file or destroys the previous one.
    pub fn save_png(&self, path: &Path, background: [f32; 3]) -> Result<()> {
        let bytes = self.encode_png(background, false)?;
        crate::io::write_atomic(path, &bytes)
    }

    /// As [`Self::save_png`], with the image's opacity as the PNG's alpha and no background.
    pub fn save_png_transparent(&self, path: &Path) -> Result<()> {
        let bytes = encode_png_rgba8(&self.to_rgba8_transparent(), self.width, self.height, false)?;
        crate::io::write_atomic(path, &bytes)
    }

    /// Largest difference of any channel, in 0..1.
    pub fn max_diff(&self, other: &Image) -> f32 {
        self.pixels
            .iter()
            .zip(&other.pixels)
            .flat_map(|(a, b)| (0..4).map(move |c| (a[c] - b[c]).abs()))
            .fold(0.0, f32::max)
    }

    /// PSNR in dB of the 8-bit RGB images over black; infinite for identical images.
    pub fn psnr(&self, other: &Image) -> f64 {
        let a = self.to_rgba8([0.0; 3]);
        let b = other.to_rgba8([0.0; 3]);
        let mut se = 0.0f64;
        let mut n = 0usize;
        for (pa, pb) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
            for c in 0..3 {
                let d = pa[c] as f64 - pb[c] as f64;
                se += d * d;
                n += 1;
            }
        }
        if se == 0.0 {
            return f64::INFINITY;
        }
        10.0 * (255.0f64 * 255.0 / (se / n as f64)).log10()
    }
}

#[inline]
pub fn to_u8(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

pub fn encode_png_rgba8(rgba: &[u8], width: u32, height: u32, fast: bool) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(png::ColorType::Rgba);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(if fast {
        png::Compression::Fastest
    } else {
        png::Compression::Balanced
    });
    let mut w = enc
        .write_header()
        .map_err(|e| Error::Invalid(format!("PNG: {e}")))?;
    w.write_image_data(rgba)
        .map_err(|e| Error::Invalid(format!("PNG: {e}")))?;
    w.finish()
        .map_err(|e| Error::Invalid(format!("PNG: {e}")))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Straight alpha: a pixel half covered by red is red at alpha 128; over black it
    /// gives the premultiplied image back.
    #[test]
    fn transparent_pixels_keep_their_colour_and_opacity() {
        let img = Image {
            width: 3,
            height: 1,
            pixels: vec![[0.5, 0.0, 0.0, 0.5], [0.0; 4], [0.2, 0.4, 0.6, 1.0]],
        };
        let t = img.to_rgba8_transparent();
        assert_eq!(&t[0..4], &[255, 0, 0, 128]);
        assert_eq!(&t[4..8], &[0, 0, 0, 0]);
        assert_eq!(&t[8..12], &img.to_rgba8([0.0; 3])[8..12]);
    }

    #[test]
    fn png_round_trip_and_metrics() {
        let mut a = Image::new(3, 2);
        a.pixels[1] = [0.5, 0.25, 0.0, 0.5];
        let png = a.encode_png([0.0; 3], true).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(png));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        r.next_frame(&mut buf).unwrap();
        assert_eq!(&buf[4..8], &[128, 64, 0, 255]);
        assert_eq!(a.psnr(&a), f64::INFINITY);
        let mut b = a.clone();
        b.pixels[0] = [0.1, 0.0, 0.0, 0.1];
        assert!(a.psnr(&b) < 40.0);
        assert!((a.max_diff(&b) - 0.1).abs() < 1e-6);
    }
}
