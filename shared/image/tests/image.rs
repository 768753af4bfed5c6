//! Decoding (formats, grey, errors), the Pillow-exact resize against fixtures made with
//! Pillow (tests/data/README.md), preprocessing layout, and — when `../shared` is present —
//! how close our preprocessing of cat.jpg is to the golden inputs (without it the test skips,
//! or fails under `DEJAVU_REQUIRE_DATA=1`).

mod common;

use std::path::{Path, PathBuf};

use common::missing;
use dejavu_image::{ImageError, Preprocessor, decode_rgb, load_rgb, resize_rgb, to_input};
use dejavu_net::{Preprocess, ResizeMode};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

#[test]
fn resize_matches_pillow_exactly() {
    let src = load_rgb(&data("pattern_41x29.png")).expect("fixture");
    for (w, h) in [(11, 7), (227, 227), (41, 13), (20, 29), (60, 17), (1, 1), (40, 28)] {
        let want = load_rgb(&data(&format!("pillow_bilinear_{w}x{h}.png"))).expect("fixture");
        let got = resize_rgb(&src, w, h);
        let diff = got.as_raw().iter().zip(want.as_raw()).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{w}x{h}: {diff} of {} values differ from Pillow", want.as_raw().len());
    }
}

#[test]
fn formats_and_grey() {
    let png = load_rgb(&data("pattern_41x29.png")).expect("png");
    let ppm = load_rgb(&data("pattern_41x29.ppm")).expect("ppm");
    assert_eq!(png, ppm);
    for g in ["grey_41x29.png", "grey_41x29.pgm"] {
        let grey = load_rgb(&data(g)).expect("grey");
        assert_eq!((grey.width(), grey.height()), (41, 29));
        for (p, q) in grey.pixels().zip(png.pixels()) {
            assert_eq!(p.0, [q.0[1]; 3], "{g}");
        }
    }
}

#[test]
fn bad_images_are_clear_errors() {
    let bytes = std::fs::read(data("pattern_41x29.png")).expect("fixture");
    let e =
        decode_rgb(&bytes[..bytes.len() / 2], Path::new("half.png")).expect_err("truncated png");
    assert!(matches!(e, ImageError::Corrupt { .. }) && e.to_string().contains("half.png"), "{e}");

    // a real JPEG, cut short
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
        .encode_image(&load_rgb(&data("pattern_41x29.png")).expect("fixture"))
        .expect("encode");
    let ok = decode_rgb(&jpeg, Path::new("ok.jpg")).expect("full jpeg");
    assert_eq!((ok.width(), ok.height()), (41, 29));
    let e = decode_rgb(&jpeg[..jpeg.len() / 3], Path::new("cut.jpg")).expect_err("truncated jpeg");
    assert!(e.to_string().contains("cut.jpg"), "{e}");

    let e = decode_rgb(b"definitely not an image, just text", Path::new("junk.jpg"))
        .expect_err("garbage");
    assert!(
        matches!(e, ImageError::Unsupported { .. }) && e.to_string().contains("junk.jpg"),
        "{e}"
    );

    // GIF is recognised by the image crate but not supported by us
    let e =
        decode_rgb(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", Path::new("a.gif")).expect_err("gif");
    assert!(matches!(e, ImageError::Unsupported { .. }), "{e}");

    let mut corrupt = jpeg.clone();
    for b in corrupt.iter_mut().skip(20).take(200) {
        *b = 0xff;
    }
    assert!(decode_rgb(&corrupt, Path::new("corrupt.jpg")).is_err());

    let e = load_rgb(Path::new("/nonexistent/x.png")).expect_err("missing");
    assert!(
        matches!(e, ImageError::Io { .. }) && e.to_string().contains("/nonexistent/x.png"),
        "{e}"
    );
}

#[test]
fn input_layout_is_bgr_chw_mean_scaled() {
    let img = image::RgbImage::from_fn(3, 2, |x, y| image::Rgb([(10 * x + y) as u8, 100, 200]));
    let pre = Preprocess {
        input_w: 3,
        input_h: 2,
        mean_bgr: [1.0, 2.0, 3.0],
        scale: 0.5,
        resize: ResizeMode::Whole,
    };
    let v = to_input(&img, &pre).expect("input");
    assert_eq!(v.len(), 18);
    assert_eq!(&v[0..6], &[99.5; 6]); // B plane: (200 - 1) / 2
    assert_eq!(&v[6..12], &[49.0; 6]); // G plane
    assert_eq!(&v[12..18], &[-1.5, 3.5, 8.5, -1.0, 4.0, 9.0]); // R plane, row-major
    let mut p = Preprocessor::new(pre).expect("pre");
    let mut batch = vec![0.0; 36];
    p.run_batch(&[&img, &img], &mut batch).expect("batch");
    assert_eq!(&batch[18..], v.as_slice());
    assert!(matches!(p.run_batch(&[&img], &mut batch), Err(ImageError::OutputSize { .. })));
    assert!(matches!(
        p.run_raw(&[0; 5], 3, 2, "frame 7", &mut batch[..18]),
        Err(ImageError::RawSize { .. })
    ));
}

/// A little-endian f32 `.npy` file: (shape, data).
fn read_npy(path: &Path) -> (Vec<usize>, Vec<f32>) {
    let b = std::fs::read(path).expect("npy");
    assert_eq!(&b[..6], b"\x93NUMPY");
    let (hlen, start) = if b[6] == 1 {
        (u16::from_le_bytes([b[8], b[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
    };
    let header = std::str::from_utf8(&b[start..start + hlen]).expect("header");
    assert!(header.contains("'<f4'") && header.contains("'fortran_order': False"), "{header}");
    let dims = header.split("'shape': (").nth(1).and_then(|s| s.split(')').next()).expect("shape");
    let shape: Vec<usize> = dims.split(',').filter_map(|d| d.trim().parse().ok()).collect();
    let data = b[start + hlen..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    (shape, data)
}

#[test]
fn cat_golden_input_closeness() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/models");
    if !models.is_dir() {
        missing(&format!("{} not found (../shared beside the repository)", models.display()));
        return;
    }
    let cat = load_rgb(&models.join("images/cat.jpg")).expect("cat");
    for (dir, size) in [("squeezenet_v1.1_imagenet", 227), ("bvlc_googlenet_imagenet", 224)] {
        let (shape, golden) = read_npy(&models.join(dir).join("golden/cat_input_bgr_meansub.npy"));
        assert_eq!(shape.iter().product::<usize>(), 3 * size * size, "{shape:?}");
        for mode in [ResizeMode::CenterCrop, ResizeMode::Whole] {
            let pre = Preprocess {
                input_w: size,
                input_h: size,
                mean_bgr: [104.0, 117.0, 123.0],
                scale: 1.0,
                resize: mode,
            };
            let ours = to_input(&cat, &pre).expect("input");
            let n = ours.len() as f32;
            let mean_abs = ours.iter().zip(&golden).map(|(a, b)| (a - b).abs()).sum::<f32>() / n;
            let max_abs = ours.iter().zip(&golden).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            let exact = ours.iter().zip(&golden).filter(|(a, b)| a == b).count() as f32 / n;
            eprintln!(
                "{dir} {mode:?}: mean |diff| {mean_abs:.3}, max {max_abs}, exact {:.1}%",
                exact * 100.0
            );
            if mode == ResizeMode::CenterCrop {
                // the goldens were made by resizing the shorter side (bilinear, antialiased) and
                // cropping the centre; SqueezeNet's is within JPEG-decoder rounding of ours
                // (image crate vs libjpeg), GoogLeNet's used a 298-wide resize where we round to 299
                let bound = if size == 227 { 1.0 } else { 5.0 };
                assert!(
                    mean_abs < bound,
                    "{dir}: centre-crop preprocessing drifted from the golden: {mean_abs}"
                );
            }
        }
    }
}
