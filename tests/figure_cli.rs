//! `vcdn figure` end to end with a tiny model on short episodes: every figure kind renders to
//! PNG, SVG and (where it has a time axis) GIF; the outputs decode, have the requested size,
//! are not blank, and SVG parses as XML; bad requests fail with one line and write nothing.

mod common;

use std::path::Path;

use common::{assert_clean_failure, ok, run_in, tiny_inspection_checkpoint};
use image::AnimationDecoder;

/// Decodes a PNG and checks it is a real picture: many colours, some ink (frames are white,
/// so most of a figure is).
fn picture(path: &Path) -> image::RgbImage {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    assert_not_blank(&img, path);
    img
}

fn assert_not_blank(img: &image::RgbImage, path: &Path) {
    let pixels = img.pixels().count();
    let ink = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(
        ink * 100 > pixels && colours.len() > 50,
        "{} looks blank: {ink} of {pixels} pixels drawn, {} colours",
        path.display(),
        colours.len()
    );
}

/// Parses an SVG as XML and checks it has the figure's parts.
fn svg(path: &Path) -> (f64, f64) {
    let text = std::fs::read_to_string(path).unwrap();
    let doc = roxmltree::Document::parse(&text)
        .unwrap_or_else(|e| panic!("{} is not XML: {e}", path.display()));
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "svg");
    let texts = doc
        .descendants()
        .filter(|n| n.tag_name().name() == "text")
        .count();
    let shapes = doc
        .descendants()
        .filter(|n| {
            matches!(
                n.tag_name().name(),
                "polyline" | "circle" | "rect" | "path" | "line" | "image"
            )
        })
        .count();
    assert!(
        texts >= 5 && shapes >= 10,
        "{}: {texts} texts, {shapes} shapes",
        path.display()
    );
    let dim = |k: &str| {
        root.attribute(k)
            .unwrap()
            .trim_end_matches("px")
            .parse::<f64>()
            .unwrap()
    };
    (dim("width"), dim("height"))
}

/// Decodes a GIF: its frames, all of one size, none blank.
fn gif(path: &Path) -> Vec<image::RgbaImage> {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let frames: Vec<image::RgbaImage> = image::codecs::gif::GifDecoder::new(file)
        .unwrap()
        .into_frames()
        .map(|f| f.unwrap().into_buffer())
        .collect();
    assert!(!frames.is_empty());
    for f in &frames {
        assert_eq!(f.dimensions(), frames[0].dimensions());
        assert_not_blank(&image::DynamicImage::ImageRgba8(f.clone()).to_rgb8(), path);
    }
    frames
}

/// The figure in three formats at two scales; returns the 1x PNG's size.
fn all_formats(dir: &Path, args: &[&str], stem: &str, gif_frames: Option<usize>) -> (u32, u32) {
    let run = |out: &str, scale: &str| {
        let mut a: Vec<&str> = args.to_vec();
        a.extend(["--out", out, "--scale", scale]);
        ok(&run_in(dir, &a));
    };
    let (png1, png2) = (format!("{stem}.png"), format!("{stem}@2.png"));
    run(&png1, "1");
    run(&png2, "2");
    let small = picture(&dir.join(&png1));
    let large = picture(&dir.join(&png2));
    // --scale multiplies the pixel size (like a dpi setting).
    assert_eq!(large.width(), 2 * small.width(), "{stem}");
    assert_eq!(large.height(), 2 * small.height(), "{stem}");
    let svg_name = format!("{stem}.svg");
    run(&svg_name, "1");
    let (w, h) = svg(&dir.join(&svg_name));
    assert_eq!(
        (w as u32, h as u32),
        small.dimensions(),
        "{stem}: SVG and PNG sizes"
    );
    let gif_name = format!("{stem}.gif");
    match gif_frames {
        Some(n) => {
            run(&gif_name, "1");
            assert_eq!(gif(&dir.join(&gif_name)).len(), n, "{stem}: GIF frames");
        }
        None => {
            let mut a: Vec<&str> = args.to_vec();
            a.extend(["--out", &gif_name]);
            assert_clean_failure(&run_in(dir, &a), "no time axis");
            assert!(!dir.join(&gif_name).exists());
        }
    }
    small.dimensions()
}

const SIM: [&str; 12] = [
    "--checkpoint",
    "ckpt",
    "--simulate",
    "--balls",
    "3",
    "--sim-frames",
    "40",
    "--size",
    "32",
    "--observe",
    "0..20",
    "--steps",
];

#[test]
fn every_figure_renders_as_png_svg_and_gif() {
    let tmp = tiny_inspection_checkpoint();
    let dir = tmp.path();

    // Keypoint panel on a frame folder: columns grow the width, the cell size is honoured.
    let kp = [
        "figure",
        "keypoints",
        "--checkpoint",
        "ckpt",
        "--video",
        "data/0",
        "--frames",
        "0,10,20",
        "--animate",
        "0..6",
        "--cell",
        "64",
    ];
    let (w3, h3) = all_formats(dir, &kp, "kp", Some(6));
    ok(&run_in(
        dir,
        &[
            "figure",
            "keypoints",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--frames",
            "0,10,20,30",
            "--cell",
            "64",
            "--scale",
            "1",
            "--out",
            "kp4.png",
        ],
    ));
    let four = picture(&dir.join("kp4.png"));
    // (The height may shrink: a wider figure fits the legend on fewer rows.)
    assert!(
        four.width() > w3 && four.height() <= h3,
        "{:?} vs {w3}x{h3}",
        four.dimensions()
    );
    ok(&run_in(
        dir,
        &[
            "figure",
            "keypoints",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--frames",
            "0,10,20",
            "--cell",
            "96",
            "--scale",
            "1",
            "--out",
            "kp96.png",
        ],
    ));
    let big = picture(&dir.join("kp96.png"));
    assert!(big.width() > w3 && big.height() > h3);

    // Dynamics: truth, model and baseline rows; one GIF frame per rollout step.
    let mut dynamics = vec!["figure", "dynamics"];
    dynamics.extend(SIM);
    dynamics.extend(["6", "--at", "2,6", "--baseline", "--cell", "64"]);
    let (dw, dh) = all_formats(dir, &dynamics, "dyn", Some(6));
    let mut no_baseline: Vec<&str> = dynamics
        .iter()
        .copied()
        .filter(|a| *a != "--baseline")
        .collect();
    no_baseline.extend(["--out", "dyn2.png", "--scale", "1"]);
    ok(&run_in(dir, &no_baseline));
    let two_rows = picture(&dir.join("dyn2.png"));
    assert!(
        two_rows.width() == dw && two_rows.height() < dh,
        "one row fewer without --baseline"
    );

    // Counterfactual: factual and counterfactual side by side.
    let mut cf = vec!["figure", "counterfactual"];
    cf.extend(SIM);
    cf.extend([
        "5",
        "--edit",
        "0-1=none",
        "--edit",
        "1-2=spring:rest=40",
        "--cell",
        "64",
    ]);
    all_formats(dir, &cf, "cf", Some(5));

    // Curves from an eval JSON (150-frame episodes, so the rollout curve exists), and from a
    // rollout JSON; no GIF (no time axis).
    ok(&run_in(
        dir,
        &[
            "simulate",
            "--episodes",
            "2",
            "--frames",
            "150",
            "--balls",
            "3",
            "--size",
            "32",
            "--out",
            "test",
        ],
    ));
    ok(&run_in(
        dir,
        &[
            "eval",
            "--checkpoint",
            "ckpt",
            "--data",
            "test",
            "--json",
            "eval.json",
        ],
    ));
    let (w, _) = all_formats(
        dir,
        &["figure", "curves", "--from", "eval.json", "--title", "tiny"],
        "curves",
        None,
    );
    // Four panels side by side: accuracy, confounder, reliability, rollout error.
    let text = std::fs::read_to_string(dir.join("curves.svg")).unwrap();
    assert!(
        text.contains("reliability of the edge probabilities (ECE"),
        "no reliability panel"
    );
    assert_eq!(w, 4 * 380, "four panels");
    let mut rollout = vec!["rollout"];
    rollout.extend(SIM);
    rollout.extend(["6", "--baseline", "--json", "rollout.json"]);
    ok(&run_in(dir, &rollout));
    ok(&run_in(
        dir,
        &[
            "figure",
            "curves",
            "--from",
            "rollout.json",
            "--out",
            "rc.svg",
        ],
    ));
    svg(&dir.join("rc.svg"));
}

#[test]
fn bad_figure_requests_fail_with_one_line_and_write_nothing() {
    let tmp = tiny_inspection_checkpoint();
    let dir = tmp.path();
    let kp = |extra: &[&str]| {
        let mut a = vec![
            "figure",
            "keypoints",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
        ];
        a.extend(extra);
        run_in(dir, &a)
    };
    assert_clean_failure(&kp(&["--out", "k.jpg"]), ".png, .svg or .gif");
    assert_clean_failure(
        &kp(&["--out", "k.png", "--frames", "0,999"]),
        "out of range",
    );
    assert_clean_failure(&kp(&["--out", "k.png", "--scale", "0"]), "--scale");
    let mut dynamics = vec!["figure", "dynamics"];
    dynamics.extend(SIM);
    dynamics.extend(["6", "--at", "7", "--out", "d.png"]);
    assert_clean_failure(&run_in(dir, &dynamics), "--at 7");
    let mut cf = vec!["figure", "counterfactual"];
    cf.extend(SIM);
    cf.extend(["6", "--edit", "0-0=rod", "--out", "c.png"]);
    assert_clean_failure(&run_in(dir, &cf), "0-0");
    std::fs::write(dir.join("junk.json"), "{\"hello\": 1}").unwrap();
    assert_clean_failure(
        &run_in(
            dir,
            &["figure", "curves", "--from", "junk.json", "--out", "j.png"],
        ),
        "neither",
    );
    std::fs::write(dir.join("broken.json"), "{\"report\": ").unwrap();
    assert_clean_failure(
        &run_in(
            dir,
            &[
                "figure",
                "curves",
                "--from",
                "broken.json",
                "--out",
                "j.png",
            ],
        ),
        "not JSON",
    );
    let files: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png") || n.ends_with(".jpg") || n.contains(".tmp"))
        .collect();
    assert!(files.is_empty(), "left behind: {files:?}");
}
