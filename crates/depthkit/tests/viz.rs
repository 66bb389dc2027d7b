//! Tests of `depthkit::viz`: colormaps against matplotlib fixtures, colorize, text, figures,
//! plots and saving.
//!
//! The fixtures in `tests/fixtures/viz/` come from `scripts/reference/export_colormap_fixtures.py`
//! (matplotlib 3.11.2, seed 20240607; see `manifest.json`).

mod common;

use std::path::Path;

use depthkit::viz::font::{draw_text_aligned, line_height, text_mask, Align};
use depthkit::viz::{
    colorize, draw_text, line_plot, save_png, save_rgb, side_by_side, text_width, ColorBar,
    Colormap, Figure, Panel, PlotOptions, RgbImage, Series,
};
use image::Rgb;

fn fixture(name: &str) -> String {
    let path = common::fixtures("viz").join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn colormaps_match_matplotlib_exactly() {
    let csv = fixture("colormap_points.csv");
    let mut checked = std::collections::BTreeMap::<String, usize>::new();
    let mut mismatches = Vec::new();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), 5, "bad fixture line {line:?}");
        let cmap: Colormap = f[0].parse().unwrap();
        let x: f32 = f[1].parse().unwrap();
        let want = [f[2].parse::<u8>().unwrap(), f[3].parse().unwrap(), f[4].parse().unwrap()];
        let got = cmap.rgb(x);
        if got != want {
            mismatches.push(format!("{cmap} x={x:?}: got {got:?}, matplotlib {want:?}"));
        }
        *checked.entry(cmap.to_string()).or_default() += 1;
    }
    assert!(mismatches.is_empty(), "{} mismatches:\n{}", mismatches.len(), mismatches.join("\n"));
    // Every colormap is covered; jet and gray (computed, not stored) at every table entry.
    assert_eq!(checked.len(), Colormap::ALL.len());
    assert!(checked.values().all(|&n| n >= 50), "{checked:?}");
    assert!(checked["jet"] >= 256 + 50 && checked["gray"] >= 256 + 50);
}

#[test]
fn colorize_default_range_mask_and_nan() {
    let cmap = Colormap::Jet;
    let values = [1.0, 2.0, 3.0, f32::NAN, 100.0, f32::INFINITY];
    let valid = [true, true, true, true, false, true];
    let img = colorize(&values, 3, 2, cmap, None, Some(&valid)).unwrap();
    assert_eq!((img.width(), img.height()), (3, 2));
    // Range is min/max over valid finite values: 1..3 (100 is masked out).
    assert_eq!(img.get_pixel(0, 0).0, cmap.rgb(0.0));
    assert_eq!(img.get_pixel(1, 0).0, cmap.rgb(0.5));
    assert_eq!(img.get_pixel(2, 0).0, cmap.rgb(1.0));
    for x in 0..3 {
        assert_eq!(img.get_pixel(x, 1).0, [0, 0, 0], "NaN, masked and inf pixels are black");
    }
}

#[test]
fn colorize_explicit_range_clamps() {
    let img =
        colorize(&[-5.0, 0.0, 5.0, 10.0, 50.0], 5, 1, Colormap::Gray, Some((0.0, 10.0)), None)
            .unwrap();
    let row: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    let lut = Colormap::Gray.lut();
    assert_eq!(row, vec![lut[0], lut[0], lut[128], lut[255], lut[255]]);
}

#[test]
fn colorize_constant_and_degenerate_inputs() {
    let img = colorize(&[2.5; 12], 4, 3, Colormap::Turbo, None, None).unwrap();
    assert!(img.pixels().all(|p| p.0 == Colormap::Turbo.lut()[0]));
    let img = colorize(&[1.0, 2.0], 2, 1, Colormap::Turbo, Some((1.5, 1.5)), None).unwrap();
    assert!(img.pixels().all(|p| p.0 == Colormap::Turbo.lut()[0]));
    let img = colorize(&[f32::NAN; 4], 2, 2, Colormap::Inferno, None, None).unwrap();
    assert!(img.pixels().all(|p| p.0 == [0, 0, 0]));
    let img = colorize(&[], 0, 7, Colormap::Spectral, None, None).unwrap();
    assert_eq!((img.width(), img.height()), (0, 7));
}

#[test]
fn colorize_rejects_bad_arguments() {
    assert!(colorize(&[1.0; 5], 2, 2, Colormap::Jet, None, None).is_err());
    assert!(colorize(&[1.0; 4], 2, 2, Colormap::Jet, None, Some(&[true; 3])).is_err());
    assert!(colorize(&[1.0; 4], 2, 2, Colormap::Jet, Some((2.0, 1.0)), None).is_err());
    assert!(colorize(&[1.0; 4], 2, 2, Colormap::Jet, Some((f32::NAN, 1.0)), None).is_err());
    assert!(colorize(&[], usize::MAX, 2, Colormap::Jet, None, None).is_err());
}

#[test]
fn text_never_panics() {
    let strings = [
        "",
        " ",
        "Raw Depth Map",
        "ünïcödé → 深度 🚀",
        "\n\t\r\0\u{7f}",
        "~!@#$%^&*()_+{}|:\"<>?`-=[]\\;',./",
        &"x".repeat(2000),
    ];
    for (i, s) in strings.iter().enumerate() {
        for scale in [0, 1, 3] {
            let mut img = RgbImage::from_pixel(50, 20, Rgb([255, 255, 255]));
            let w = draw_text(&mut img, i as i64 * 7 - 20, -5, s, scale, Rgb([0, 0, 0]));
            assert_eq!(w, text_width(s, scale));
            draw_text_aligned(
                &mut img,
                (49, 19),
                s,
                scale,
                Rgb([9, 9, 9]),
                (Align::End, Align::End),
            );
            let mask = text_mask(s, scale);
            assert_eq!(mask.height(), line_height(scale));
        }
    }
    // Non-ASCII characters get a visible placeholder box of a fixed width.
    assert_eq!(text_width("é", 1), text_width("深", 1));
    assert!(text_mask("é", 1).pixels().any(|p| p.0[0] == 255));
}

fn solid(w: u32, h: u32, v: u8) -> RgbImage {
    RgbImage::from_pixel(w, h, Rgb([v, v, v]))
}

#[test]
fn figure_row_layout() {
    let fig = Figure::new()
        .panel(Panel::new(solid(100, 50, 10)).title("Image"))
        .panel(Panel::new(solid(200, 100, 20)).title("Raw Depth Map"))
        .panel(Panel::new(solid(40, 100, 30)).title("Masked Depth Map"));
    let layout = fig.layout();
    assert_eq!(layout.scale, 1);
    // Scaled to the tallest height (100): widths 200, 200, 40 (the last column is as wide as
    // its title).
    let sizes: Vec<(u32, u32)> = layout.images.iter().map(|r| (r.2, r.3)).collect();
    assert_eq!(sizes, vec![(200, 100), (200, 100), (40, 100)]);
    let ys: Vec<u32> = layout.images.iter().map(|r| r.1).collect();
    assert!(ys.iter().all(|&y| y == ys[0] && y >= line_height(1)), "titles sit above: {ys:?}");
    // Panels do not overlap and run left to right.
    for w in layout.images.windows(2) {
        assert!(w[0].0 + w[0].2 < w[1].0);
    }
    let title_w = text_width("Masked Depth Map", 1);
    assert!(layout.width >= 200 + 200 + title_w + 2 * 20);
    let img = fig.render();
    assert_eq!((img.width(), img.height()), (layout.width, layout.height));
    // The panel pixels are where the layout says, and the corners are white background.
    let (x, y, w, h) = layout.images[1];
    assert_eq!(img.get_pixel(x + w / 2, y + h / 2).0, [20, 20, 20]);
    assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]);
    assert_eq!(img.get_pixel(img.width() - 1, img.height() - 1).0, [255, 255, 255]);
}

#[test]
fn figure_grid_colorbar_and_fixed_height() {
    let bar = ColorBar::new(Colormap::Jet, 0.5, 9.7).unit("m").label("Depth");
    let ticks = bar.ticks();
    assert!((4..=6).contains(&ticks.len()), "{ticks:?}");
    assert!(ticks.iter().all(|(t, l)| (0.5..=9.7).contains(t) && l.ends_with(" m")));
    let fig = Figure::new()
        .columns(2)
        .panel_height(60)
        .title("Worst images")
        .panel(Panel::new(solid(120, 90, 1)))
        .panel(Panel::new(solid(120, 90, 2)).colorbar(bar))
        .panel(Panel::new(solid(80, 80, 3)).title("third"));
    let layout = fig.layout();
    assert_eq!(layout.images.len(), 3);
    assert!(layout.images.iter().all(|r| r.3 == 60));
    assert_eq!(layout.images[0].2, 80);
    assert_eq!(layout.images[2].2, 60);
    // Two rows: the third panel is below the first.
    assert!(layout.images[2].1 > layout.images[0].1 + 60);
    let (bx, by, bw, bh) = layout.colorbars[1].unwrap();
    assert!(layout.colorbars[0].is_none() && layout.colorbars[2].is_none());
    assert!(bx > layout.images[1].0 + 80 && bh == 60 && bx + bw < layout.width);
    let img = fig.render();
    assert_eq!((img.width(), img.height()), (layout.width, layout.height));
    // Top of the bar is the high end of jet, bottom the low end.
    assert_eq!(img.get_pixel(bx + bw / 2, by + 2).0, Colormap::Jet.rgb(1.0 - 2.5 / 60.0));
    assert_eq!(img.get_pixel(bx + bw / 2, by + bh - 3).0, Colormap::Jet.rgb(2.5 / 60.0));
}

#[test]
fn figure_degenerate_inputs() {
    let img = Figure::new().render();
    assert!(img.width() > 0 && img.height() > 0);
    let fig = Figure::new()
        .panel(Panel::new(RgbImage::new(0, 0)).title("empty"))
        .panel(Panel::new(solid(3, 1, 0)).colorbar(ColorBar::new(Colormap::Gray, 2.0, 2.0)));
    let layout = fig.layout();
    let img = fig.render();
    assert_eq!((img.width(), img.height()), (layout.width, layout.height));
    let bar = ColorBar::new(Colormap::Gray, f32::NAN, 1.0);
    let _ = Figure::new().panel(Panel::new(solid(4, 4, 0)).colorbar(bar)).render();
    let sbs = side_by_side(&[&solid(10, 20, 0), &solid(5, 10, 9), &RgbImage::new(0, 0)], 50);
    assert_eq!((sbs.width(), sbs.height()), (10 + 50 + 10 + 50 + 20, 20));
}

#[test]
fn plots_of_degenerate_series() {
    let opts = PlotOptions { title: "Loss".into(), x_label: "epoch".into(), ..Default::default() };
    let cases: Vec<Vec<Series>> = vec![
        vec![],
        vec![Series::new("train", vec![])],
        vec![Series::new("train", vec![(1.0, 0.5)])],
        vec![Series::new("train", vec![(1.0, 0.5), (2.0, 0.5)])],
        vec![Series::new("nan", vec![(f64::NAN, 1.0), (1.0, f64::INFINITY)])],
        vec![Series::new("big", vec![(0.0, -1e12), (1e9, 1e12)])],
    ];
    for series in &cases {
        for log_y in [false, true] {
            let img = line_plot(series, &PlotOptions { log_y, ..opts.clone() });
            assert_eq!((img.width(), img.height()), (640, 480));
        }
    }
    // A single point is visible as a marker in the first series colour.
    let img = line_plot(&cases[2], &PlotOptions { legend: false, ..opts.clone() });
    assert!(img.pixels().any(|p| p.0 == depthkit::viz::plot::SERIES_COLORS[0]));
    let img = line_plot(&cases[2], &PlotOptions { width: 0, height: 0, scale: 2, ..opts });
    assert_eq!((img.width(), img.height()), (128, 96));
}

#[test]
fn saving_png_and_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let img = colorize(&[0.0, 1.0, 2.0, 3.0], 2, 2, Colormap::Inferno, None, None).unwrap();
    let png = dir.path().join("a/depth.png");
    save_rgb(&img, &png).unwrap();
    assert_eq!(image::open(&png).unwrap().to_rgb8(), img);
    let forced = dir.path().join("depth.bin");
    save_png(&img, &forced).unwrap();
    assert_eq!(image::load_from_memory(&std::fs::read(&forced).unwrap()).unwrap().to_rgb8(), img);
    let jpg = dir.path().join("fig.JPG");
    Figure::new().panel(Panel::new(img.clone()).title("x")).save(&jpg).unwrap();
    assert_eq!(&std::fs::read(&jpg).unwrap()[..2], &[0xFF, 0xD8]);
    let err = save_rgb(&img, &dir.path().join("depth.tiff")).unwrap_err();
    assert!(err.to_string().contains("depth.tiff"), "{err}");
    assert!(!dir.path().join("depth.tiff").exists());
    // Only the outputs exist: no temporary files are left behind.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names.len(), 3, "{names:?}");
}

/// Writes example figures for a visual check when `DEPTHKIT_VIZ_OUT` names a folder
/// (`DEPTHKIT_VIZ_OUT=/tmp/viz cargo test -p depthkit --test viz examples`).
#[test]
fn examples() {
    let Some(out) = std::env::var_os("DEPTHKIT_VIZ_OUT") else { return };
    let out = Path::new(&out);
    let (w, h) = (256usize, 192usize);
    let mut depth = vec![0f32; w * h];
    let mut valid = vec![true; w * h];
    let mut rgb = RgbImage::new(w as u32, h as u32);
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
            let d = 1.0 + 8.0 * fy + 2.0 * (fx * 6.0).sin();
            depth[y * w + x] = d;
            valid[y * w + x] = !((fx - 0.7).powi(2) + (fy - 0.3).powi(2) < 0.01 || x < 8);
            rgb.put_pixel(x as u32, y as u32, Rgb([(fx * 255.0) as u8, (fy * 255.0) as u8, 128]));
        }
    }
    let (lo, hi) = (0.5, 11.0);
    let raw = colorize(&depth, w, h, Colormap::Jet, Some((lo, hi)), None).unwrap();
    let masked = colorize(&depth, w, h, Colormap::Jet, Some((lo, hi)), Some(&valid)).unwrap();
    Figure::new()
        .panel(Panel::new(rgb.clone()).title("Image"))
        .panel(Panel::new(raw).title("Raw Depth Map"))
        .panel(
            Panel::new(masked)
                .title("Masked Depth Map")
                .colorbar(ColorBar::new(Colormap::Jet, lo, hi).unit("m")),
        )
        .save(&out.join("show.png"))
        .unwrap();
    let big = colorize(&depth, w, h, Colormap::Spectral, None, None).unwrap();
    Figure::new()
        .scale(2)
        .panel_height(400)
        .panel(Panel::new(rgb.clone()).title("Original Image"))
        .panel(
            Panel::new(big)
                .title("Predicted Depth Map")
                .colorbar(ColorBar::new(Colormap::Spectral, 0.3, 0.9).label("disparity")),
        )
        .save(&out.join("train_x2.jpg"))
        .unwrap();
    let mut grid = Figure::new().columns(4).title("Worst 2 images");
    for cmap in [Colormap::Spectral, Colormap::Turbo] {
        let c = colorize(&depth, w, h, cmap, None, None).unwrap();
        let err = colorize(&depth, w, h, Colormap::Inferno, None, None).unwrap();
        grid =
            grid.panel(Panel::new(rgb.clone()).title("Image"))
                .panel(Panel::new(c.clone()).title("Ground truth"))
                .panel(Panel::new(c).title(format!("Prediction ({cmap})")))
                .panel(Panel::new(err).title("Abs. error").colorbar(
                    ColorBar::new(Colormap::Inferno, 0.0, 0.37).unit("m").label("error"),
                ));
    }
    grid.save(&out.join("eval_grid.png")).unwrap();
    let gradients: Vec<f32> = (0..256 * 20).map(|i| (i % 256) as f32 / 255.0).collect();
    let mut strips = Figure::new().columns(1).scale(1);
    for cmap in Colormap::ALL {
        let img = colorize(&gradients, 256, 20, cmap, Some((0.0, 1.0)), None).unwrap();
        strips = strips.panel(Panel::new(img).title(cmap.matplotlib_name()));
    }
    strips.save(&out.join("colormaps.png")).unwrap();
    let train: Vec<(f64, f64)> =
        (1..=20).map(|e| (e as f64, 2.0 * (-0.2 * e as f64).exp() + 0.1)).collect();
    let val: Vec<(f64, f64)> =
        (1..=20).map(|e| (e as f64, 2.1 * (-0.15 * e as f64).exp() + 0.2)).collect();
    let series = [Series::new("train", train), Series::new("val", val)];
    let opts = PlotOptions {
        title: "Loss".into(),
        x_label: "epoch".into(),
        y_label: "SiLog loss".into(),
        ..Default::default()
    };
    save_png(&line_plot(&series, &opts), &out.join("loss.png")).unwrap();
    let opts = PlotOptions { log_y: true, ..opts };
    save_png(&line_plot(&series, &opts), &out.join("loss_log.png")).unwrap();
    save_png(&side_by_side(&[&rgb, &rgb], 50), &out.join("side_by_side.png")).unwrap();
    let one = [Series::new("train", vec![(1.0, 0.731)]), Series::new("val", vec![])];
    save_png(&line_plot(&one, &opts), &out.join("loss_one_point.png")).unwrap();
    let wide = [Series::new(
        "lr",
        (0..500).map(|i| (i as f64 * 0.37, 1e-4 * (1.0 - i as f64 / 500.0).powf(0.9))).collect(),
    )];
    let opts =
        PlotOptions { title: "Learning rate".into(), y_label: "lr".into(), ..Default::default() };
    save_png(&line_plot(&wide, &opts), &out.join("lr.png")).unwrap();
}

#[test]
fn oversized_requests_are_bounded() {
    // 40 panels of 8192 x 8192 in one row: the layout is huge, but nothing is allocated
    // for it and save refuses with the path in the message.
    let panels = (0..40).map(|_| Panel::new(solid(1, 1, 0)));
    let mut fig = Figure::new().panel_height(u32::MAX);
    for p in panels {
        fig = fig.panel(p);
    }
    let layout = fig.layout();
    assert!(layout.width > depthkit::viz::figure::MAX_FIGURE_SIDE);
    let dir = tempfile::tempdir().unwrap();
    let err = fig.save(&dir.path().join("huge.png")).unwrap_err();
    assert!(err.to_string().contains("huge.png"), "{err}");
    // Tiny and huge ranges terminate.
    let s = [Series::new("a", vec![(0.0, 1e-320), (1e-320, 2e-320)])];
    let img = line_plot(&s, &PlotOptions::default());
    assert_eq!(img.width(), 640);
    let s = [Series::new("a", vec![(-f64::MAX, -f64::MAX), (f64::MAX, f64::MAX)])];
    let _ = line_plot(&s, &PlotOptions::default());
    let img =
        line_plot(&[], &PlotOptions { width: 2000, height: 48, scale: 16, ..Default::default() });
    assert_eq!(img.width(), depthkit::viz::plot::MAX_PLOT_SIDE);
}
