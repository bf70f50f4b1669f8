//! What every figure shares: the embedded font, an in-memory RGB canvas that becomes a PNG file,
//! and the colours.
//!
//! Text is drawn with DejaVu Sans compiled into the binary (`analysis/assets/`, its licence
//! beside it) and registered with plotters' `ab_glyph` renderer, so drawing needs no installed
//! font, no fontconfig and no system library. Pixels go into a buffer that the `png` crate
//! encodes; the file is written atomically, so a reader never sees half a picture.

use anyhow::{Context, Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};
use std::path::Path;
use std::sync::OnceLock;

/// The family name figures ask for; [`ensure_font`] registers DejaVu Sans under it.
pub const FONT: &str = "sans-serif";

static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Registers the embedded font once per process (every figure calls it before drawing text).
pub fn ensure_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok =
        *REGISTERED.get_or_init(|| register_font(FONT, FontStyle::Normal, DEJAVU_SANS).is_ok());
    if ok {
        Ok(())
    } else {
        Err(anyhow!("the embedded DejaVu Sans font does not parse"))
    }
}

/// The drawing area figures draw on.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Draws a `width × height` picture with `draw` on a white background and writes it to `path`
/// as an 8-bit RGB PNG.
pub fn render_png(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> Result<()>,
) -> Result<()> {
    ensure_font()?;
    let mut pixels = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| anyhow!("clearing the canvas: {e}"))?;
        draw(&root).with_context(|| format!("drawing {}", path.display()))?;
        root.present()
            .map_err(|e| anyhow!("drawing {}: {e}", path.display()))?;
    }
    let bytes = encode_png(&pixels, width, height)
        .with_context(|| format!("encoding {}", path.display()))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    psqd_core::durable::write_atomic(path, &bytes)
        .with_context(|| format!("writing {}", path.display()))
}

/// `pixels` (RGB, row-major) as PNG bytes.
fn encode_png(pixels: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Best);
    let mut w = enc.write_header()?;
    w.write_image_data(pixels)?;
    w.finish()?;
    Ok(out)
}

/// Turns a plotters error (which borrows nothing but is not `Send` for every backend) into an
/// anyhow error that says what was being drawn.
pub fn drawing<T, E: std::fmt::Display>(what: &str, r: Result<T, E>) -> Result<T> {
    r.map_err(|e| anyhow!("{what}: {e}"))
}

/// A black text style of the embedded font, `size` pixels.
pub fn text(size: impl Into<f64>) -> TextStyle<'static> {
    (FONT, size.into()).into_font().color(&BLACK)
}

/// A polyline through `points` as separate two-point segments. plotters joins the segments of a
/// line wider than one pixel with mitred corners, and at a sharp reversal (a random walk, a
/// noisy loss, a folded arm) the inner mitre shoots far off the plot; separate segments have
/// no joins.
pub fn segments<C: Copy + 'static>(
    points: &[C],
    style: ShapeStyle,
) -> impl Iterator<Item = PathElement<C>> + '_ {
    points
        .windows(2)
        .map(move |w| PathElement::new(vec![w[0], w[1]], style))
}

/// A number as a short label: three decimals at most, trailing zeros dropped, scientific
/// notation when very small or large.
pub fn short_number(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(0.01..1e4).contains(&a) {
        format!("{v:.1e}")
    } else {
        let s = format!("{v:.3}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        if s == "-0" {
            "0".to_owned()
        } else {
            s.to_owned()
        }
    }
}

/// Ten distinct strong colours (matplotlib's `tab10` with red swapped for a dark teal, since red
/// means "violated" in every figure).
pub const STRONG: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(0, 128, 128),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// What a violating episode is drawn in.
pub const VIOLATION: RGBColor = RGBColor(214, 39, 40);

/// Where the arbiter fell back below the agent's level.
pub const FALLBACK: RGBColor = RGBColor(255, 127, 14);

/// Obstacles and forbidden zones.
pub const FORBIDDEN: RGBColor = RGBColor(120, 120, 120);

/// Goal lines and targets.
pub const GOAL: RGBColor = RGBColor(0, 150, 70);

/// Anchors of the viridis colour map (matplotlib's, at 0, 1/8, …, 1).
const VIRIDIS: [(u8, u8, u8); 9] = [
    (68, 1, 84),
    (71, 44, 122),
    (59, 81, 139),
    (44, 113, 142),
    (33, 144, 141),
    (39, 173, 129),
    (92, 200, 99),
    (170, 220, 50),
    (253, 231, 37),
];

/// `v` on the viridis colour map over `[lo, hi]` (dark blue at `lo`, yellow at `hi`; values
/// outside are clamped, a NaN is the low end).
pub fn viridis(v: f32, lo: f32, hi: f32) -> RGBColor {
    let t = if hi > lo {
        ((v - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.5
    };
    let t = if t.is_nan() { 0.0 } else { t };
    let x = t * (VIRIDIS.len() - 1) as f32;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f32;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let mix = |p: u8, q: u8| (f32::from(p) + f * (f32::from(q) - f32::from(p))).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// The `i`-th strong colour.
pub fn strong(i: usize) -> RGBColor {
    STRONG[i % STRONG.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_numbers_drop_trailing_zeros_and_go_scientific_at_the_ends() {
        assert_eq!(short_number(0.5), "0.5");
        assert_eq!(short_number(-0.25), "-0.25");
        assert_eq!(short_number(3.0), "3");
        assert_eq!(short_number(0.1234), "0.123");
        assert_eq!(short_number(0.0), "0");
        assert_eq!(short_number(-0.0001), "-1.0e-4");
        assert_eq!(short_number(25000.0), "2.5e4");
    }

    #[test]
    fn viridis_runs_from_dark_blue_to_yellow_and_clamps() {
        assert_eq!(viridis(0.0, 0.0, 1.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0, 0.0, 1.0), RGBColor(253, 231, 37));
        assert_eq!(viridis(0.5, 0.0, 1.0), RGBColor(33, 144, 141));
        assert_eq!(viridis(-3.0, 0.0, 1.0), viridis(0.0, 0.0, 1.0));
        assert_eq!(viridis(7.0, 0.0, 1.0), viridis(1.0, 0.0, 1.0));
        assert_eq!(viridis(f32::NAN, 0.0, 1.0), viridis(0.0, 0.0, 1.0));
    }
}

#[cfg(test)]
pub mod testing {
    //! Reading a written PNG back, for the figure tests.

    use std::path::{Path, PathBuf};

    /// A fresh directory for one test's files.
    pub fn temp_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("psqd-plots-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// The size of the PNG at `path` and how many distinct colours its pixels have.
    pub fn decode(path: &Path) -> (u32, u32, usize) {
        let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .unwrap_or_else(|e| panic!("{} is not a PNG: {e}", path.display()));
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        let px = info.color_type.samples();
        let mut colours: Vec<&[u8]> = buf[..info.buffer_size()].chunks(px).collect();
        colours.sort_unstable();
        colours.dedup();
        (info.width, info.height, colours.len())
    }

    /// Asserts that `path` is a PNG of at least `min` pixels that is not one flat colour (at
    /// least `colours` distinct colours: axes, text, data).
    pub fn assert_picture(path: &Path, min: (u32, u32), colours: usize) {
        let (w, h, n) = decode(path);
        assert!(
            w >= min.0 && h >= min.1,
            "{}: {w}×{h}, want at least {}×{}",
            path.display(),
            min.0,
            min.1
        );
        assert!(
            n >= colours,
            "{}: {n} distinct colours, want at least {colours}",
            path.display()
        );
    }
}
