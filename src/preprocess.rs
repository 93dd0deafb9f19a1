//! Frame preprocessing: decode (PNG/JPEG) or take raw RGB8, resize to the model's image size,
//! normalise with the ImageNet mean/std, laid out channel-first for the frame encoder.
use std::io::Cursor;

use image::imageops::FilterType;
use image::{ImageBuffer, ImageFormat, Rgb, RgbImage};

use crate::error::{Error, Result};
use crate::views::{centre_crop, Views};

/// ImageNet normalisation (DINOv2's).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// One input frame, borrowed from a request.
#[derive(Debug, Clone, Copy)]
pub enum FrameRef<'a> {
    /// PNG or JPEG bytes.
    Encoded(&'a [u8]),
    /// RGB8, rows top to bottom, `width * height * 3` bytes.
    Raw {
        width: u32,
        height: u32,
        rgb: &'a [u8],
    },
}

/// Size limits on frames, checked before anything is decoded.
#[derive(Debug, Clone, Copy)]
pub struct FrameLimits {
    pub max_pixels: u64,
    pub max_side: u32,
}

impl FrameLimits {
    /// Checks a frame's size against the limits.
    pub fn check(&self, width: u32, height: u32) -> Result<()> {
        if width == 0 || height == 0 {
            return Err(Error::InvalidInput(format!(
                "frame has zero size ({width}x{height})"
            )));
        }
        if width > self.max_side || height > self.max_side {
            return Err(Error::InvalidInput(format!(
                "frame of {width}x{height} exceeds the limit of {} pixels per side",
                self.max_side
            )));
        }
        if width as u64 * height as u64 > self.max_pixels {
            return Err(Error::InvalidInput(format!(
                "frame of {width}x{height} exceeds the limit of {} pixels",
                self.max_pixels
            )));
        }
        Ok(())
    }
}

/// Format and size of encoded image bytes, read from the header only.
pub fn probe_encoded(bytes: &[u8]) -> Result<(ImageFormat, u32, u32)> {
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::InvalidInput(format!("cannot read image: {e}")))?;
    let format = match reader.format() {
        Some(f @ (ImageFormat::Png | ImageFormat::Jpeg)) => f,
        Some(other) => {
            return Err(Error::InvalidInput(format!(
                "unsupported image format {other:?} (PNG or JPEG expected)"
            )))
        }
        None => {
            return Err(Error::InvalidInput(
                "undecodable image: not a PNG or JPEG".into(),
            ))
        }
    };
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| Error::InvalidInput(format!("undecodable {format:?} image: {e}")))?;
    Ok((format, w, h))
}

/// Checks that encoded bytes hold a whole image, not one cut off (decoders may fill the missing
/// rows silently): a JPEG needs its end-of-image marker after the scan data (inside scan data
/// 0xFF is always followed by 0x00 or a restart marker, so FF D9 can only be the marker), a PNG
/// its IEND chunk.
fn check_complete(format: ImageFormat, bytes: &[u8]) -> Result<()> {
    let find = |hay: &[u8], needle: &[u8]| hay.windows(needle.len()).rposition(|w| w == needle);
    match format {
        ImageFormat::Jpeg => {
            let sos = bytes.windows(2).position(|w| w == [0xFF, 0xDA]);
            let eoi = find(bytes, &[0xFF, 0xD9]);
            match (sos, eoi) {
                (Some(s), Some(e)) if e > s => Ok(()),
                (None, _) => Err(Error::InvalidInput(
                    "truncated JPEG: no scan data (start-of-scan marker missing)".into(),
                )),
                _ => Err(Error::InvalidInput(
                    "truncated JPEG: the image data ends without its end-of-image marker".into(),
                )),
            }
        }
        ImageFormat::Png => match find(bytes, b"IEND") {
            Some(i) if bytes.len() >= i + 8 => Ok(()),
            _ => Err(Error::InvalidInput(
                "truncated PNG: the image data ends without its IEND chunk".into(),
            )),
        },
        _ => Ok(()),
    }
}

/// Checks a frame without decoding pixels: raw sizes match, encoded headers parse and the
/// encoded image is whole, size limits.
pub fn check_frame(frame: FrameRef<'_>, limits: &FrameLimits) -> Result<()> {
    match frame {
        FrameRef::Raw { width, height, rgb } => {
            limits.check(width, height)?;
            let expected = width as u64 * height as u64 * 3;
            if rgb.len() as u64 != expected {
                return Err(Error::InvalidInput(format!(
                    "raw frame of {width}x{height} needs {expected} bytes of RGB8, got {}",
                    rgb.len()
                )));
            }
            Ok(())
        }
        FrameRef::Encoded(bytes) => check_encoded(bytes, limits).map(|_| ()),
    }
}

/// The format of encoded bytes whose header parses, within `limits`, and whole; what
/// [`check_frame`] checks of an encoded frame and [`decode_within`] before it decodes.
fn check_encoded(bytes: &[u8], limits: &FrameLimits) -> Result<ImageFormat> {
    if bytes.is_empty() {
        return Err(Error::InvalidInput("encoded frame is empty".into()));
    }
    let (format, w, h) = probe_encoded(bytes)?;
    limits.check(w, h)?;
    check_complete(format, bytes)?;
    Ok(format)
}

/// The largest image any decode here will allocate for: 64 Mpx (192 MiB of RGB8), 16384 px a
/// side. A few hundred bytes of JPEG header can announce 16396 x 9472 pixels (a fuzzer found
/// one); callers check their own, stricter limits first (the server's `--max-frame-*`, which
/// it refuses to set above these).
pub const DECODE_LIMITS: FrameLimits = FrameLimits {
    max_pixels: 1 << 26,
    max_side: 16384,
};

/// Decodes PNG/JPEG bytes to RGB8 within [`DECODE_LIMITS`].
pub fn decode(bytes: &[u8]) -> Result<RgbImage> {
    decode_within(bytes, &DECODE_LIMITS)
}

/// Decodes PNG/JPEG bytes to RGB8, refusing (before allocating) an image whose header
/// announces more than `limits`, and one that is cut off.
pub fn decode_within(bytes: &[u8], limits: &FrameLimits) -> Result<RgbImage> {
    let format = check_encoded(bytes, limits)?;
    let img = image::load_from_memory_with_format(bytes, format)
        .map_err(|e| Error::InvalidInput(format!("undecodable image: {e}")))?;
    Ok(img.to_rgb8())
}

/// Turns frames into the frame encoder's input.
#[derive(Debug, Clone, Copy)]
pub struct Preprocessor {
    pub width: u32,
    pub height: u32,
}

impl Preprocessor {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width: width as u32,
            height: height as u32,
        }
    }

    /// Values per preprocessed frame (3 · H · W).
    pub fn frame_len(&self) -> usize {
        3 * self.width as usize * self.height as usize
    }

    /// Preprocesses one frame into `out` (length `frame_len()`, layout [3, H, W]).
    pub fn frame_into(&self, frame: FrameRef<'_>, out: &mut [f32]) -> Result<()> {
        self.frame_views_into(frame, &Views::WHOLE, out)
    }

    /// Preprocesses one frame at each of `views` (decoded once) into `out`: `views.len()`
    /// consecutive slots of `frame_len()` values, view k the frame's centred crop at
    /// `views[k]` (`crate::views::centre_crop`) resized to the model's input.
    pub fn frame_views_into(
        &self,
        frame: FrameRef<'_>,
        views: &Views,
        out: &mut [f32],
    ) -> Result<()> {
        if out.len() != views.len() * self.frame_len() {
            return Err(Error::InvalidInput(format!(
                "output buffer of {} values, expected {} views of {}",
                out.len(),
                views.len(),
                self.frame_len()
            )));
        }
        match frame {
            FrameRef::Encoded(bytes) => {
                let img = decode(bytes)?;
                self.views_into(&img, views, out)
            }
            FrameRef::Raw { width, height, rgb } => {
                let img: ImageBuffer<Rgb<u8>, &[u8]> = ImageBuffer::from_raw(width, height, rgb)
                    .ok_or_else(|| {
                        Error::InvalidInput(format!(
                            "raw frame of {width}x{height} needs {} bytes, got {}",
                            width as u64 * height as u64 * 3,
                            rgb.len()
                        ))
                    })?;
                self.views_into(&img, views, out)
            }
        }
    }

    fn views_into<C>(
        &self,
        img: &ImageBuffer<Rgb<u8>, C>,
        views: &Views,
        out: &mut [f32],
    ) -> Result<()>
    where
        C: std::ops::Deref<Target = [u8]>,
    {
        let (w, h) = (self.width, self.height);
        for (&zoom, slot) in views
            .as_slice()
            .iter()
            .zip(out.chunks_exact_mut(self.frame_len()))
        {
            let (x0, y0, cw, ch) = centre_crop(img.width(), img.height(), zoom);
            let whole = (cw, ch) == (img.width(), img.height());
            if whole && (cw, ch) == (w, h) {
                // Already the model's size: no copy.
                self.normalise_into(img.as_raw(), slot);
                continue;
            }
            let resized = if whole {
                image::imageops::resize(img, w, h, FilterType::Triangle)
            } else {
                let crop = image::imageops::crop_imm(img, x0, y0, cw, ch);
                image::imageops::resize(&*crop, w, h, FilterType::Triangle)
            };
            self.normalise_into(resized.as_raw(), slot);
        }
        Ok(())
    }

    /// Normalises RGB8 pixels of the model's input size into `out` ([3, H, W]).
    fn normalise_into(&self, pixels: &[u8], out: &mut [f32]) {
        let plane = (self.width * self.height) as usize;
        for (i, px) in pixels.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * plane + i] = (px[c] as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| Rgb([(x * 7) as u8, (y * 5) as u8, 99]));
        let mut buf = Vec::new();
        img.write_to(&mut Cursor::new(&mut buf), ImageFormat::Png)
            .expect("encode png");
        buf
    }

    const LIMITS: FrameLimits = FrameLimits {
        max_pixels: 1 << 20,
        max_side: 2048,
    };

    #[test]
    fn a_view_is_the_centred_crop_resized() {
        // 20x10 raw frame; the view at 0.5 is its 10x5 centre (x 5..15, y 2..7, rounded half
        // to even), cut by hand here and preprocessed whole.
        let (w, h) = (20u32, 10u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut centre = Vec::new();
        for y in 2..7 {
            let row = (y * w * 3) as usize;
            centre.extend_from_slice(&rgb[row + 15..row + 45]);
        }
        let p = Preprocessor::new(14, 14);
        let views = Views::parse("1,0.5").expect("views");
        let mut both = vec![0f32; 2 * p.frame_len()];
        let frame = FrameRef::Raw {
            width: w,
            height: h,
            rgb: &rgb,
        };
        p.frame_views_into(frame, &views, &mut both)
            .expect("two views");
        let (mut whole, mut cut) = (vec![0f32; p.frame_len()], vec![0f32; p.frame_len()]);
        p.frame_into(frame, &mut whole).expect("whole");
        let cropped = FrameRef::Raw {
            width: 10,
            height: 5,
            rgb: &centre,
        };
        p.frame_into(cropped, &mut cut).expect("centre");
        assert_eq!(&both[..p.frame_len()], &whole[..]);
        assert_eq!(&both[p.frame_len()..], &cut[..]);
        assert_ne!(whole, cut);
        // The buffer must hold every view.
        let mut short = vec![0f32; p.frame_len()];
        assert!(p.frame_views_into(frame, &views, &mut short).is_err());
    }

    #[test]
    fn raw_and_png_agree() {
        let img = RgbImage::from_fn(30, 20, |x, y| Rgb([(x * 7) as u8, (y * 5) as u8, 99]));
        let p = Preprocessor::new(28, 14);
        let mut a = vec![0f32; p.frame_len()];
        let mut b = vec![0f32; p.frame_len()];
        p.frame_into(FrameRef::Encoded(&png(30, 20)), &mut a)
            .expect("png frame");
        p.frame_into(
            FrameRef::Raw {
                width: 30,
                height: 20,
                rgb: img.as_raw(),
            },
            &mut b,
        )
        .expect("raw frame");
        assert_eq!(a, b);
    }

    #[test]
    fn normalisation_of_a_constant_frame() {
        let rgb = vec![255u8; 14 * 14 * 3];
        let p = Preprocessor::new(14, 14);
        let mut out = vec![0f32; p.frame_len()];
        p.frame_into(
            FrameRef::Raw {
                width: 14,
                height: 14,
                rgb: &rgb,
            },
            &mut out,
        )
        .expect("frame");
        let expect = (1.0 - IMAGENET_MEAN[2]) / IMAGENET_STD[2];
        assert!((out[2 * 196 + 5] - expect).abs() < 1e-6);
    }

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| Rgb([(x * 7) as u8, (y * 5) as u8, 99]));
        let mut buf = Vec::new();
        img.write_to(&mut Cursor::new(&mut buf), ImageFormat::Jpeg)
            .expect("encode jpeg");
        buf
    }

    #[test]
    fn a_jpeg_header_announcing_a_huge_image_is_refused_before_decoding() {
        // Found by `scripts/fuzz.sh` (target `frame`): 695 bytes whose SOF0 says 9472 x 16396;
        // decoding it took over 14 s and 466 MB. Now refused from the header, at once.
        let bytes = include_bytes!("../tests/fixtures/fuzz/huge-jpeg-header.jpg");
        let t = std::time::Instant::now();
        let e = decode(bytes).unwrap_err();
        assert!(e.to_string().contains("9472x16396"), "{e}");
        assert!(t.elapsed() < std::time::Duration::from_secs(1));
        let e = decode_within(bytes, &LIMITS).unwrap_err();
        assert!(e.to_string().contains("exceeds the limit"), "{e}");
        assert!(check_frame(FrameRef::Encoded(bytes), &LIMITS).is_err());
    }

    #[test]
    fn images_cut_off_are_rejected_though_the_decoder_would_take_them() {
        let whole = jpeg(64, 48);
        let cut = &whole[..whole.len() * 2 / 3];
        // The defect: the decoder alone fills in the missing rows and says nothing.
        assert!(image::load_from_memory(cut).is_ok());
        let e = check_frame(FrameRef::Encoded(cut), &LIMITS).unwrap_err();
        assert!(e.to_string().contains("truncated JPEG"), "{e}");
        let e = decode(cut).unwrap_err();
        assert!(e.to_string().contains("truncated JPEG"), "{e}");
        check_frame(FrameRef::Encoded(&whole), &LIMITS).expect("whole jpeg");
        decode(&whole).expect("whole jpeg decodes");

        let whole = png(64, 48);
        let cut = &whole[..whole.len() - 10];
        let e = check_frame(FrameRef::Encoded(cut), &LIMITS).unwrap_err();
        assert!(e.to_string().contains("truncated PNG"), "{e}");
        check_frame(FrameRef::Encoded(&whole), &LIMITS).expect("whole png");
    }

    #[test]
    fn bad_frames_are_named() {
        let e = check_frame(FrameRef::Encoded(b"not an image"), &LIMITS).unwrap_err();
        assert!(e.to_string().contains("PNG or JPEG"), "{e}");
        let e = check_frame(
            FrameRef::Raw {
                width: 4,
                height: 4,
                rgb: &[0; 10],
            },
            &LIMITS,
        )
        .unwrap_err();
        assert!(e.to_string().contains("needs 48 bytes"), "{e}");
        let e = check_frame(FrameRef::Encoded(&png(4000, 2)), &LIMITS).unwrap_err();
        assert!(e.to_string().contains("per side"), "{e}");
        let mut truncated = png(20, 20);
        truncated.truncate(40);
        let p = Preprocessor::new(14, 14);
        let mut out = vec![0f32; p.frame_len()];
        assert!(p
            .frame_into(FrameRef::Encoded(&truncated), &mut out)
            .is_err());
    }
}
