//! Report plots (PNG and SVG, drawn with `plotters`): what `--report DIR`
//! writes for `zfocus calibrate` and `zfocus analyze`.
//!
//! - `focus_measures.{png,svg}`: every focus measure, min-max normalised,
//!   against z (paper 1, Fig. 2a).
//! - `gpr_fit.{png,svg}`: held-out (cross-validated) GPR estimates against
//!   the true z, with their +-2 sigma band.
//! - `residuals.{png,svg}`: estimate minus truth against z.
//! - `depth_vs_time.{png,svg}` (analyze): the estimate, its +-2 sigma band
//!   and the truth over time (paper 1, Fig. 6).
//!
//! This module draws; it computes nothing that a caller cannot check.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

/// Drawing failed (usually: the folder cannot be written).
#[derive(Debug, thiserror::Error)]
#[error("cannot write the plot {}: {detail}", path.display())]
pub struct ReportError {
    /// The file.
    pub path: PathBuf,
    /// Why.
    pub detail: String,
}

/// DejaVu Sans (host/assets/fonts, its licence beside it): the text of every plot, drawn
/// with plotters' `ab_glyph`, so no system font library is needed.
static SANS: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

/// Registers [`SANS`] as plotters' `sans-serif` (captions and axis labels), once.
fn register_font() -> Result<(), String> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, SANS).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err("the shipped font DejaVuSans.ttf does not parse".into())
    }
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mark {
    /// A polyline through the points in order.
    Line,
    /// A small dot at each point.
    Dots,
}

/// One named series of a chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Its legend entry.
    pub name: String,
    /// `(x, y)` points.
    pub points: Vec<(f64, f64)>,
    /// Line or dots.
    pub mark: Mark,
}

/// A shaded band `lo..hi` over x (a +-2 sigma interval), drawn under the series.
#[derive(Debug, Clone)]
pub struct Band {
    /// Its legend entry.
    pub name: String,
    /// `(x, lo, hi)`, in increasing x.
    pub points: Vec<(f64, f64, f64)>,
}

/// One chart: title, axis labels, series and an optional band.
#[derive(Debug, Clone)]
pub struct Chart {
    /// Title above the plot.
    pub title: String,
    /// Label of the x axis, with units.
    pub x_label: String,
    /// Label of the y axis, with units.
    pub y_label: String,
    /// The series, drawn in order.
    pub series: Vec<Series>,
    /// A band under the series.
    pub band: Option<Band>,
}

impl Series {
    /// A series drawn as a polyline.
    pub fn line(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
            mark: Mark::Line,
        }
    }

    /// A series drawn as dots.
    pub fn dots(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
            mark: Mark::Dots,
        }
    }
}

impl Chart {
    /// A chart of `series` without a band.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
        series: Vec<Series>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series,
            band: None,
        }
    }
}

const SIZE: (u32, u32) = (900, 560);

impl Chart {
    /// Writes `DIR/STEM.png` and `DIR/STEM.svg`, each drawn in memory and renamed into
    /// place when complete ([`crate::outfile::write_atomic`]); returns both paths.
    pub fn write(&self, dir: &Path, stem: &str) -> Result<Vec<PathBuf>, ReportError> {
        std::fs::create_dir_all(dir).map_err(|e| ReportError {
            path: dir.to_owned(),
            detail: e.to_string(),
        })?;
        let png = dir.join(format!("{stem}.png"));
        let svg = dir.join(format!("{stem}.svg"));
        let fail = |path: &Path| {
            let path = path.to_owned();
            move |detail: String| ReportError { path, detail }
        };
        let mut rgb = vec![0u8; SIZE.0 as usize * SIZE.1 as usize * 3];
        {
            let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
            self.draw(&root).map_err(fail(&png))?;
            root.present().map_err(|e| fail(&png)(e.to_string()))?;
        }
        let image = image::RgbImage::from_raw(SIZE.0, SIZE.1, rgb)
            .ok_or_else(|| fail(&png)("the drawing has the wrong size".into()))?;
        let mut bytes = std::io::Cursor::new(Vec::new());
        image
            .write_to(&mut bytes, image::ImageFormat::Png)
            .map_err(|e| fail(&png)(e.to_string()))?;
        crate::outfile::write_atomic(&png, bytes.get_ref())
            .map_err(|e| fail(&png)(e.to_string()))?;
        let mut text = String::new();
        {
            let root = SVGBackend::with_string(&mut text, SIZE).into_drawing_area();
            self.draw(&root).map_err(fail(&svg))?;
            root.present().map_err(|e| fail(&svg)(e.to_string()))?;
        }
        crate::outfile::write_atomic(&svg, text.as_bytes())
            .map_err(|e| fail(&svg)(e.to_string()))?;
        Ok(vec![png, svg])
    }

    /// The data's extent, padded by 5 %, never empty.
    fn ranges(&self) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
        let mut xs = (f64::INFINITY, f64::NEG_INFINITY);
        let mut ys = (f64::INFINITY, f64::NEG_INFINITY);
        let mut add = |x: f64, y: f64| {
            if x.is_finite() && y.is_finite() {
                xs = (xs.0.min(x), xs.1.max(x));
                ys = (ys.0.min(y), ys.1.max(y));
            }
        };
        for s in &self.series {
            for &(x, y) in &s.points {
                add(x, y);
            }
        }
        if let Some(b) = &self.band {
            for &(x, lo, hi) in &b.points {
                add(x, lo);
                add(x, hi);
            }
        }
        let pad = |(lo, hi): (f64, f64)| {
            if !lo.is_finite() {
                return 0.0..1.0;
            }
            let span = (hi - lo).max(1e-9 * lo.abs().max(1.0));
            (lo - 0.05 * span)..(hi + 0.05 * span)
        };
        (pad(xs), pad(ys))
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        register_font()?;
        let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
        root.fill(&WHITE).map_err(e)?;
        let (xr, yr) = self.ranges();
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(42)
            .y_label_area_size(64)
            .build_cartesian_2d(xr, yr)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(e)?;
        if let Some(b) = &self.band {
            let mut poly: Vec<(f64, f64)> = b.points.iter().map(|&(x, _, hi)| (x, hi)).collect();
            poly.extend(b.points.iter().rev().map(|&(x, lo, _)| (x, lo)));
            let fill = BLUE.mix(0.18);
            chart
                .draw_series(std::iter::once(Polygon::new(poly, fill.filled())))
                .map_err(e)?
                .label(&b.name)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 16, y + 5)], fill.filled()));
        }
        for (i, s) in self.series.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let pts = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite());
            let anno = match s.mark {
                Mark::Line => chart
                    .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(e)?,
                Mark::Dots => chart
                    .draw_series(pts.map(|p| Circle::new(p, 2, color.filled())))
                    .map_err(e)?,
            };
            anno.label(&s.name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(3))
            });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(e)?;
        Ok(())
    }
}

/// Each column of `values` min-max normalised to [0, 1] (a constant column
/// becomes 0).
pub fn normalise(values: &[f64]) -> Vec<f64> {
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let span = hi - lo;
    values
        .iter()
        .map(|v| if span > 0.0 { (v - lo) / span } else { 0.0 })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_png_and_svg_with_the_data() {
        let dir = std::env::temp_dir().join(format!("zfocus-report-{}", std::process::id()));
        let chart = Chart {
            title: "test".into(),
            x_label: "z (um)".into(),
            y_label: "value".into(),
            series: vec![Series {
                name: "line".into(),
                points: (0..50)
                    .map(|i| (i as f64, (i as f64 * 0.2).sin()))
                    .collect(),
                mark: Mark::Line,
            }],
            band: Some(Band {
                name: "band".into(),
                points: (0..50).map(|i| (i as f64, -1.0, 1.0)).collect(),
            }),
        };
        let paths = chart.write(&dir, "t").unwrap();
        let png = image::open(&paths[0]).unwrap().to_rgb8();
        assert_eq!(png.dimensions(), SIZE);
        // Not blank: the band and the line put colour on the white.
        let coloured = png.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(coloured > 5_000, "{coloured} non-white pixels");
        let svg = std::fs::read_to_string(&paths[1]).unwrap();
        assert!(svg.contains("<svg") && svg.contains("z (um)"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Issue 17: the text comes from the shipped font (no fontconfig): a caption puts
    /// dark pixels in the title band, which holds only the plot's top border without one.
    #[test]
    fn captions_are_drawn_with_the_shipped_font() {
        let render = |title: &str| {
            let mut buf = vec![255u8; (SIZE.0 * SIZE.1 * 3) as usize];
            {
                let root = BitMapBackend::with_buffer(&mut buf, SIZE).into_drawing_area();
                let chart = Chart {
                    title: title.into(),
                    x_label: "z (um)".into(),
                    y_label: "value".into(),
                    series: vec![],
                    band: None,
                };
                chart.draw(&root).unwrap();
                root.present().unwrap();
            }
            buf
        };
        // The caption's band: the top 36 rows (22 px text under a 12 px margin).
        let dark = |b: &[u8]| {
            b[..(SIZE.0 * 36 * 3) as usize]
                .chunks_exact(3)
                .filter(|p| p.iter().all(|&v| v < 128))
                .count()
        };
        let with = dark(&render("Depth from focus"));
        let without = dark(&render(""));
        assert!(without < 40, "{without} dark pixels without a caption");
        assert!(
            with > without + 150,
            "{with} dark pixels in the caption band against {without} without"
        );
    }

    #[test]
    fn normalise_maps_to_unit_range() {
        assert_eq!(normalise(&[2.0, 4.0, 3.0]), vec![0.0, 1.0, 0.5]);
        assert_eq!(normalise(&[1.0, 1.0]), vec![0.0, 0.0]);
    }

    #[test]
    fn an_unwritable_folder_is_an_error_naming_it() {
        let chart = Chart {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            series: vec![],
            band: None,
        };
        let e = chart.write(Path::new("/proc/zfocus-no"), "x").unwrap_err();
        assert!(e.to_string().contains("/proc/zfocus-no"), "{e}");
    }
}
