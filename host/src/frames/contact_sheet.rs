//! Contact sheets: many frames, downscaled and labelled, on one 8-bit gray image,
//! such as the through-focus strips `zfocus sim sheet` writes for the README.
//!
//! Tiles keep their camera brightness (each is scaled by its own bit depth to 8 bits,
//! never stretched), so contrast changes through focus stay visible. Labels use a
//! built-in 5x7 pixel font; no font files are read. Writing the sheet to disk is
//! [`super::write::write_png`]'s job.

use super::{Frame, Pixels};

/// One frame on a sheet and the caption under it.
#[derive(Debug, Clone)]
pub struct SheetTile {
    /// The frame.
    pub frame: Frame,
    /// The caption, e.g. "-1.5 um" (lower case and digits read best; upper case is
    /// drawn as lower case).
    pub label: String,
}

/// How a contact sheet is laid out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ContactSheet {
    /// Tiles per row.
    pub columns: usize,
    /// Width of a tile, px; its height keeps the frames' aspect ratio.
    pub tile_width_px: u32,
    /// A line of text above the tiles.
    pub title: Option<String>,
}

/// Why a sheet could not be laid out.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SheetError {
    /// No tiles.
    #[error("a contact sheet needs at least one frame")]
    Empty,
    /// Zero columns or a zero tile width.
    #[error("a contact sheet needs at least one column and tiles at least 8 px wide")]
    BadLayout,
    /// Tiles of different sizes.
    #[error("tile {tile} is {got_width}x{got_height} px, but tile 0 is {width}x{height} px")]
    MixedSizes {
        /// The odd tile.
        tile: usize,
        /// Tile 0's width, px.
        width: u32,
        /// Tile 0's height, px.
        height: u32,
        /// The odd tile's width, px.
        got_width: u32,
        /// The odd tile's height, px.
        got_height: u32,
    },
}

/// Blank space around and between tiles, px.
const MARGIN_PX: u32 = 8;
/// Font magnification.
const TEXT_SCALE: u32 = 2;
/// Glyph cell: 5x7 pixels and one pixel of spacing.
const GLYPH_W: u32 = 6;
const GLYPH_H: u32 = 7;
/// The sheet's background and ink.
const PAPER: u8 = 255;
const INK: u8 = 0;

impl ContactSheet {
    /// Lays out `tiles` in rows of `columns`, captions under each; returns an
    /// 8-bit gray frame (index 0, time 0, no ground truth).
    pub fn render(&self, tiles: &[SheetTile]) -> Result<Frame, SheetError> {
        let first = tiles.first().ok_or(SheetError::Empty)?;
        if self.columns == 0 || self.tile_width_px < 8 {
            return Err(SheetError::BadLayout);
        }
        let (w, h) = (first.frame.width_px, first.frame.height_px);
        for (i, t) in tiles.iter().enumerate() {
            if (t.frame.width_px, t.frame.height_px) != (w, h) {
                return Err(SheetError::MixedSizes {
                    tile: i,
                    width: w,
                    height: h,
                    got_width: t.frame.width_px,
                    got_height: t.frame.height_px,
                });
            }
        }
        let tw = self.tile_width_px;
        let th = ((u64::from(tw) * u64::from(h)).div_ceil(u64::from(w.max(1)))).max(1) as u32;
        let columns = self.columns.min(tiles.len()) as u32;
        let rows = tiles.len().div_ceil(self.columns) as u32;
        let text_h = GLYPH_H * TEXT_SCALE;
        let caption_h = text_h + 2 * 3;
        let title_h = if self.title.is_some() {
            text_h + MARGIN_PX
        } else {
            0
        };
        let cell_w = tw + MARGIN_PX;
        let cell_h = th + caption_h + MARGIN_PX;
        let width = MARGIN_PX + columns * cell_w;
        let height = MARGIN_PX + title_h + rows * cell_h;
        let mut canvas = Canvas {
            width,
            height,
            pixels: vec![PAPER; width as usize * height as usize],
        };
        if let Some(title) = &self.title {
            canvas.text(MARGIN_PX, MARGIN_PX, title, tw * columns);
        }
        for (i, tile) in tiles.iter().enumerate() {
            let (col, row) = (i as u32 % columns, i as u32 / columns);
            let x0 = MARGIN_PX + col * cell_w;
            let y0 = MARGIN_PX + title_h + row * cell_h;
            let scaled = downscale_to_8bit(&tile.frame, tw, th);
            canvas.blit(x0, y0, tw, th, &scaled);
            // Centre the caption under the tile, clipped to its width.
            let text_w = tile.label.chars().count() as u32 * GLYPH_W * TEXT_SCALE;
            let tx = x0 + tw.saturating_sub(text_w) / 2;
            canvas.text(tx, y0 + th + 3, &tile.label, tw);
        }
        Ok(Frame {
            index: 0,
            timestamp_s: 0.0,
            width_px: width,
            height_px: height,
            bit_depth: 8,
            pixels: Pixels::Gray8(canvas.pixels),
            truth: None,
            notes: Vec::new(),
        })
    }
}

struct Canvas {
    width: u32,
    height: u32,
    pixels: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: u32, y: u32, v: u8) {
        if x < self.width && y < self.height {
            self.pixels[y as usize * self.width as usize + x as usize] = v;
        }
    }

    fn blit(&mut self, x0: u32, y0: u32, w: u32, h: u32, src: &[u8]) {
        for y in 0..h {
            for x in 0..w {
                self.set(x0 + x, y0 + y, src[(y * w + x) as usize]);
            }
        }
    }

    /// Draws `text` with its top-left corner at (x0, y0), at most `max_w` px wide.
    fn text(&mut self, x0: u32, y0: u32, text: &str, max_w: u32) {
        let cell = GLYPH_W * TEXT_SCALE;
        for (i, c) in text.chars().enumerate() {
            let gx = x0 + i as u32 * cell;
            if (i as u32 + 1) * cell > max_w + TEXT_SCALE {
                break;
            }
            let rows = glyph(c);
            for (ry, bits) in rows.iter().enumerate() {
                for rx in 0..5u32 {
                    if bits & (0b10000 >> rx) != 0 {
                        for sy in 0..TEXT_SCALE {
                            for sx in 0..TEXT_SCALE {
                                self.set(
                                    gx + rx * TEXT_SCALE + sx,
                                    y0 + ry as u32 * TEXT_SCALE + sy,
                                    INK,
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The frame resized to `tw` x `th` (area average when shrinking, nearest pixel when
/// growing), as 8 bits scaled by the frame's bit depth.
fn downscale_to_8bit(frame: &Frame, tw: u32, th: u32) -> Vec<u8> {
    let (w, h) = (frame.width_px as usize, frame.height_px as usize);
    let max = f64::from(frame.max_value());
    let mut out = Vec::with_capacity(tw as usize * th as usize);
    let span = |o: u32, t: u32, n: usize| {
        let a = o as usize * n / t as usize;
        let b = ((o as usize + 1) * n / t as usize).max(a + 1).min(n);
        (a.min(n - 1), b)
    };
    for oy in 0..th {
        let (y0, y1) = span(oy, th, h);
        for ox in 0..tw {
            let (x0, x1) = span(ox, tw, w);
            let mut sum = 0.0;
            for y in y0..y1 {
                for x in x0..x1 {
                    sum += f64::from(frame.pixels.get(y * w + x).unwrap_or(0));
                }
            }
            let mean = sum / ((y1 - y0) * (x1 - x0)) as f64;
            out.push((mean / max * 255.0).round().clamp(0.0, 255.0) as u8);
        }
    }
    out
}

/// The 5x7 bitmap of `c`, one row per byte, bit 4 the leftmost column. Upper case is
/// drawn as lower case; characters without a glyph as '?'.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_lowercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '/' => [0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        ' ' => [0x00; 7],
        'a' => [0x00, 0x00, 0x0E, 0x01, 0x0F, 0x11, 0x0F],
        'b' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E],
        'c' => [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E],
        'd' => [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F],
        'e' => [0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E],
        'f' => [0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08],
        'g' => [0x00, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'h' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11],
        'i' => [0x04, 0x00, 0x0C, 0x04, 0x04, 0x04, 0x0E],
        'j' => [0x02, 0x00, 0x06, 0x02, 0x02, 0x12, 0x0C],
        'k' => [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12],
        'l' => [0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'm' => [0x00, 0x00, 0x1A, 0x15, 0x15, 0x11, 0x11],
        'n' => [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11],
        'o' => [0x00, 0x00, 0x0E, 0x11, 0x11, 0x11, 0x0E],
        'p' => [0x00, 0x00, 0x1E, 0x11, 0x1E, 0x10, 0x10],
        'q' => [0x00, 0x00, 0x0D, 0x13, 0x0F, 0x01, 0x01],
        'r' => [0x00, 0x00, 0x16, 0x19, 0x10, 0x10, 0x10],
        's' => [0x00, 0x00, 0x0E, 0x10, 0x0E, 0x01, 0x1E],
        't' => [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06],
        'u' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D],
        'v' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'w' => [0x00, 0x00, 0x11, 0x11, 0x15, 0x15, 0x0A],
        'x' => [0x00, 0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11],
        'y' => [0x00, 0x00, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'z' => [0x00, 0x00, 0x1F, 0x02, 0x04, 0x08, 0x1F],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gray16(w: u32, h: u32, value: u16, bits: u8) -> Frame {
        Frame {
            index: 0,
            timestamp_s: 0.0,
            width_px: w,
            height_px: h,
            bit_depth: bits,
            pixels: Pixels::Gray16(vec![value; (w * h) as usize]),
            truth: None,
            notes: Vec::new(),
        }
    }

    #[test]
    fn tiles_keep_their_brightness_by_bit_depth() {
        // Half scale of a 12-bit camera is mid gray, not white.
        let f = gray16(64, 32, 2048, 12);
        let px = downscale_to_8bit(&f, 16, 8);
        assert_eq!(px.len(), 16 * 8);
        assert!(px.iter().all(|&p| p == 128), "{px:?}");
    }

    #[test]
    fn layout_has_the_documented_size() {
        let tiles: Vec<SheetTile> = (0..5)
            .map(|i| SheetTile {
                frame: gray16(100, 50, 1000 * i, 16),
                label: format!("{i} um"),
            })
            .collect();
        let sheet = ContactSheet {
            columns: 3,
            tile_width_px: 40,
            title: Some("test".into()),
        };
        let f = sheet.render(&tiles).unwrap();
        // 3 columns of 40 + 8 margin, plus the left margin.
        assert_eq!(f.width_px, 8 + 3 * 48);
        // Title 14 + 8, then 2 rows of (20 tile + 20 caption + 8 margin), plus top margin.
        assert_eq!(f.height_px, 8 + 22 + 2 * 48);
        // Some ink was laid down for the captions.
        assert!(matches!(&f.pixels, Pixels::Gray8(v) if v.contains(&INK)));
    }

    #[test]
    fn mixed_sizes_and_empty_sheets_are_refused() {
        let sheet = ContactSheet {
            columns: 2,
            tile_width_px: 32,
            title: None,
        };
        assert_eq!(sheet.render(&[]), Err(SheetError::Empty));
        let tiles = [
            SheetTile {
                frame: gray16(10, 10, 0, 16),
                label: String::new(),
            },
            SheetTile {
                frame: gray16(12, 10, 0, 16),
                label: String::new(),
            },
        ];
        assert_eq!(
            sheet.render(&tiles).unwrap_err().to_string(),
            "tile 1 is 12x10 px, but tile 0 is 10x10 px"
        );
    }
}
