//! Text on the published plots: a 3 x 5 pixel font drawn at twice its size, enough for
//! axis titles and tick values (the `image` crate draws no text, and a font crate for a few
//! labels would be a dependency for little).

type Rgb = image::Rgb<u8>;

/// Pixels per font cell (each glyph is 3 x 5 cells, one empty column between glyphs).
const SCALE: u32 = 2;
/// Horizontal advance of one character, pixels.
pub(super) const ADVANCE: u32 = 4 * SCALE;
/// Height of a line of text, pixels.
pub(super) const HEIGHT: u32 = 5 * SCALE;

/// The glyphs, rows top to bottom, `#` set. Lower-case text is drawn in capitals.
const GLYPHS: &[(char, [&str; 5])] = &[
    ('0', ["###", "#.#", "#.#", "#.#", "###"]),
    ('1', [".#.", "##.", ".#.", ".#.", "###"]),
    ('2', ["###", "..#", "###", "#..", "###"]),
    ('3', ["###", "..#", ".##", "..#", "###"]),
    ('4', ["#.#", "#.#", "###", "..#", "..#"]),
    ('5', ["###", "#..", "###", "..#", "###"]),
    ('6', ["###", "#..", "###", "#.#", "###"]),
    ('7', ["###", "..#", "..#", ".#.", ".#."]),
    ('8', ["###", "#.#", "###", "#.#", "###"]),
    ('9', ["###", "#.#", "###", "..#", "###"]),
    ('.', ["...", "...", "...", "...", ".#."]),
    (',', ["...", "...", "...", ".#.", "#.."]),
    (':', ["...", ".#.", "...", ".#.", "..."]),
    ('-', ["...", "...", "###", "...", "..."]),
    ('+', ["...", ".#.", "###", ".#.", "..."]),
    ('=', ["...", "###", "...", "###", "..."]),
    ('(', ["..#", ".#.", ".#.", ".#.", "..#"]),
    (')', ["#..", ".#.", ".#.", ".#.", "#.."]),
    ('/', ["..#", "..#", ".#.", "#..", "#.."]),
    ('_', ["...", "...", "...", "...", "###"]),
    (' ', ["...", "...", "...", "...", "..."]),
    ('A', [".#.", "#.#", "###", "#.#", "#.#"]),
    ('B', ["##.", "#.#", "##.", "#.#", "##."]),
    ('C', [".##", "#..", "#..", "#..", ".##"]),
    ('D', ["##.", "#.#", "#.#", "#.#", "##."]),
    ('E', ["###", "#..", "##.", "#..", "###"]),
    ('F', ["###", "#..", "##.", "#..", "#.."]),
    ('G', [".##", "#..", "#.#", "#.#", ".##"]),
    ('H', ["#.#", "#.#", "###", "#.#", "#.#"]),
    ('I', ["###", ".#.", ".#.", ".#.", "###"]),
    ('J', ["..#", "..#", "..#", "#.#", ".#."]),
    ('K', ["#.#", "#.#", "##.", "#.#", "#.#"]),
    ('L', ["#..", "#..", "#..", "#..", "###"]),
    ('M', ["#.#", "###", "###", "#.#", "#.#"]),
    ('N', ["##.", "#.#", "#.#", "#.#", "#.#"]),
    ('O', [".#.", "#.#", "#.#", "#.#", ".#."]),
    ('P', ["##.", "#.#", "##.", "#..", "#.."]),
    ('Q', [".#.", "#.#", "#.#", "##.", ".##"]),
    ('R', ["##.", "#.#", "##.", "#.#", "#.#"]),
    ('S', [".##", "#..", ".#.", "..#", "##."]),
    ('T', ["###", ".#.", ".#.", ".#.", ".#."]),
    ('U', ["#.#", "#.#", "#.#", "#.#", "###"]),
    ('V', ["#.#", "#.#", "#.#", "#.#", ".#."]),
    ('W', ["#.#", "#.#", "###", "###", "#.#"]),
    ('X', ["#.#", "#.#", ".#.", "#.#", "#.#"]),
    ('Y', ["#.#", "#.#", ".#.", ".#.", ".#."]),
    ('Z', ["###", "..#", ".#.", "#..", "###"]),
];

/// A character's glyph; one the font lacks is drawn as a full block, so it shows.
fn glyph(c: char) -> [&'static str; 5] {
    let c = c.to_ascii_uppercase();
    GLYPHS.iter().find(|(g, _)| *g == c).map_or(["###"; 5], |(_, rows)| *rows)
}

/// Width of `text` in pixels.
pub(super) fn width(text: &str) -> u32 {
    (text.chars().count() as u32 * ADVANCE).saturating_sub(SCALE)
}

/// Draws `text` with its top-left corner at (x, y); what falls outside the image is cut.
pub(super) fn draw(image: &mut image::RgbImage, x: u32, y: u32, text: &str, colour: Rgb) {
    for (i, c) in text.chars().enumerate() {
        let left = x + i as u32 * ADVANCE;
        for (row, bits) in glyph(c).iter().enumerate() {
            for (column, bit) in bits.chars().enumerate() {
                if bit != '#' {
                    continue;
                }
                for dy in 0..SCALE {
                    for dx in 0..SCALE {
                        let (px, py) = (left + column as u32 * SCALE + dx, y + row as u32 * SCALE + dy);
                        if px < image.width() && py < image.height() {
                            image.put_pixel(px, py, colour);
                        }
                    }
                }
            }
        }
    }
}

/// Draws `text` so that it ends at x (right-aligned), top at y.
pub(super) fn draw_right(image: &mut image::RgbImage, right: u32, y: u32, text: &str, colour: Rgb) {
    draw(image, right.saturating_sub(width(text)), y, text, colour);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_glyph_is_three_by_five_and_distinct() {
        for (c, rows) in GLYPHS {
            assert!(rows.iter().all(|r| r.len() == 3 && r.chars().all(|b| b == '#' || b == '.')), "{c}");
        }
        for (i, (a, rows_a)) in GLYPHS.iter().enumerate() {
            for (b, rows_b) in &GLYPHS[i + 1..] {
                assert!(a != b && rows_a != rows_b, "{a} and {b}");
            }
        }
    }

    #[test]
    fn text_sets_the_glyphs_pixels_and_nothing_else() {
        let white = image::Rgb([255, 255, 255]);
        let mut image = image::RgbImage::from_pixel(40, 20, white);
        draw(&mut image, 2, 3, "1.", image::Rgb([0, 0, 0]));
        let set: usize = image.pixels().filter(|p| **p != white).count();
        // '1' has 8 cells set, '.' one; each cell is SCALE x SCALE pixels.
        assert_eq!(set, 9 * (SCALE * SCALE) as usize);
        // The top row of '1' is ".#.": its middle cell at x = 2 + SCALE.
        assert_ne!(*image.get_pixel(2 + SCALE, 3), white);
        assert_eq!(*image.get_pixel(2, 3), white);
        assert_eq!(width("1."), 2 * ADVANCE - SCALE);
        // Lower case is drawn as capitals; an unknown character as a block.
        assert_eq!(glyph('a'), glyph('A'));
        assert_eq!(glyph('~'), ["###"; 5]);
    }
}
