use crate::overlay::WHITE;
use crate::{RgbImage, VizError};

/// Images side by side, left to right, `gap` white pixels apart, top-aligned; shorter ones are
/// padded with white to the tallest. No images give an empty (0×0) image.
pub fn hstack(images: &[RgbImage], gap: u32) -> Result<RgbImage, VizError> {
    stack(images, gap, Direction::Across)
}

/// Images one above the other, top to bottom, `gap` white pixels apart, left-aligned; narrower
/// ones are padded with white to the widest. No images give an empty (0×0) image.
pub fn vstack(images: &[RgbImage], gap: u32) -> Result<RgbImage, VizError> {
    stack(images, gap, Direction::Down)
}

/// Images in a grid of `columns` cells per row (row-major), `gap` white pixels apart. Every cell
/// is as large as the largest image in each direction, so columns and rows line up; each image
/// sits at its cell's top-left corner. No images give an empty (0×0) image.
pub fn grid_of(images: &[RgbImage], columns: usize, gap: u32) -> Result<RgbImage, VizError> {
    if columns == 0 {
        return Err(VizError::Zero { field: "columns" });
    }
    if images.is_empty() {
        return RgbImage::new(0, 0, WHITE);
    }
    let cell_w = images.iter().map(RgbImage::width).max().unwrap_or(0);
    let cell_h = images.iter().map(RgbImage::height).max().unwrap_or(0);
    let cols = columns.min(images.len()) as u64;
    let rows = images.len().div_ceil(columns) as u64;
    let span = |n: u64, cell: u32| n * u64::from(cell) + (n - 1) * u64::from(gap);
    let (width, height) = (span(cols, cell_w), span(rows, cell_h));
    let too_large = || VizError::TooLarge {
        what: "image",
        width,
        height,
        limit: "2^28 pixels",
    };
    let width32 = u32::try_from(width).map_err(|_| too_large())?;
    let height32 = u32::try_from(height).map_err(|_| too_large())?;
    let mut out = RgbImage::new(width32, height32, WHITE)?;
    for (i, img) in images.iter().enumerate() {
        let (c, r) = ((i % columns) as u32, (i / columns) as u32);
        // Both products fit: they are at most `width` / `height`, which fit u32.
        out.paste(img, c * (cell_w + gap), r * (cell_h + gap));
    }
    Ok(out)
}

#[derive(Clone, Copy, PartialEq)]
enum Direction {
    Across,
    Down,
}

/// One row or one column of images; the other dimension is the largest image's.
fn stack(images: &[RgbImage], gap: u32, direction: Direction) -> Result<RgbImage, VizError> {
    let along = |img: &RgbImage| match direction {
        Direction::Across => img.width(),
        Direction::Down => img.height(),
    };
    let across = |img: &RgbImage| match direction {
        Direction::Across => img.height(),
        Direction::Down => img.width(),
    };
    let gaps = u64::from(gap) * images.len().saturating_sub(1) as u64;
    let length = images.iter().map(|i| u64::from(along(i))).sum::<u64>() + gaps;
    let breadth = images
        .iter()
        .map(|i| u64::from(across(i)))
        .max()
        .unwrap_or(0);
    let (width, height) = match direction {
        Direction::Across => (length, breadth),
        Direction::Down => (breadth, length),
    };
    let too_large = VizError::TooLarge {
        what: "image",
        width,
        height,
        limit: "2^28 pixels",
    };
    let (Ok(w), Ok(h)) = (u32::try_from(width), u32::try_from(height)) else {
        return Err(too_large);
    };
    let mut out = RgbImage::new(w, h, WHITE)?;
    let mut at = 0u32;
    for img in images {
        match direction {
            Direction::Across => out.paste(img, at, 0),
            Direction::Down => out.paste(img, 0, at),
        }
        at = at.saturating_add(along(img)).saturating_add(gap);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solid(w: u32, h: u32, v: u8) -> RgbImage {
        RgbImage::new(w, h, [v; 3]).unwrap()
    }

    fn check(img: &RgbImage, size: (u32, u32), samples: &[((u32, u32), u8)]) {
        assert_eq!((img.width(), img.height()), size);
        for &((x, y), v) in samples {
            assert_eq!(img.pixel(x, y), Some([v; 3]), "({x}, {y})");
        }
    }

    #[test]
    fn hstack_pads_to_the_tallest() {
        // 2×3 of 1, gap 1, 3×1 of 2: 2 + 1 + 3 = 6 wide, 3 high.
        let img = hstack(&[solid(2, 3, 1), solid(3, 1, 2)], 1).unwrap();
        check(
            &img,
            (6, 3),
            &[
                ((1, 2), 1),
                ((2, 0), 255),
                ((3, 0), 2),
                ((5, 0), 2),
                ((3, 1), 255),
            ],
        );
    }

    #[test]
    fn vstack_pads_to_the_widest() {
        // 2×3 over 3×1 with gap 2: 3 wide, 3 + 2 + 1 = 6 high.
        let img = vstack(&[solid(2, 3, 1), solid(3, 1, 2)], 2).unwrap();
        check(
            &img,
            (3, 6),
            &[((1, 2), 1), ((2, 0), 255), ((0, 4), 255), ((2, 5), 2)],
        );
    }

    #[test]
    fn grid_of_aligns_cells() {
        // Five images in rows of two, cells 3×2 (the largest), gap 1: 7 wide, 3·2 + 2 = 8 high.
        let imgs: Vec<_> = (0..5)
            .map(|i| {
                solid(
                    if i == 1 { 3 } else { 2 },
                    if i == 4 { 2 } else { 1 },
                    i * 10,
                )
            })
            .collect();
        let img = grid_of(&imgs, 2, 1).unwrap();
        check(
            &img,
            (7, 8),
            &[
                ((0, 0), 0),
                ((4, 0), 10),
                ((6, 0), 10),
                ((0, 3), 20),
                ((4, 3), 30),
                ((0, 6), 40),
                ((0, 7), 40),
                ((4, 6), 255),
            ],
        );
    }

    #[test]
    fn degenerate_inputs() {
        assert_eq!(hstack(&[], 4).unwrap().width(), 0);
        assert_eq!(vstack(&[], 4).unwrap().height(), 0);
        assert_eq!(
            grid_of(&[solid(1, 1, 0)], 0, 0),
            Err(VizError::Zero { field: "columns" })
        );
        assert!(matches!(
            hstack(&[solid(1, 1, 0), solid(1, 1, 0)], u32::MAX),
            Err(VizError::TooLarge { .. })
        ));
        assert!(matches!(
            vstack(&[solid(1, 1, 0), solid(1, 1, 0)], u32::MAX),
            Err(VizError::TooLarge { .. })
        ));
    }
}
