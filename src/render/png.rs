//! PNG encoding of rendered frames: RGB, 8 bit, fdeflate's fast path with adaptive row
//! filters (a few times faster than zlib level 6 and, on noisy frames, nearly as small).

use super::RenderError;

/// Encodes a square RGB8 frame (`size * size * 3` bytes, row-major, top row first) as PNG.
pub(crate) fn encode_png(rgb: &[u8], size: u32) -> Result<Vec<u8>, RenderError> {
    let side = size as usize;
    let expected = side * side * 3;
    if rgb.len() != expected || size == 0 {
        return Err(RenderError::BufferSize {
            expected,
            actual: rgb.len(),
        });
    }
    // Noisy 8-bit frames compress to roughly their raw size; reserve that once.
    let mut out = Vec::with_capacity(expected + expected / 8 + 256);
    let mut encoder = png::Encoder::new(&mut out, size, size);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fastest);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(out)
}

/// Why a frame's PNG does not decode.
#[derive(Debug, thiserror::Error)]
pub(crate) enum DecodeError {
    #[error(transparent)]
    Png(#[from] png::DecodingError),
    #[error("expected an 8-bit RGB PNG, found {0}")]
    Format(String),
}

/// A decoded frame: RGB8 bytes, row-major, top row first.
pub(crate) struct Decoded {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// Decodes one of fovea's frames (8-bit RGB), the one PNG decoder every reader of frames uses.
pub(crate) fn decode_rgb(png_bytes: &[u8]) -> Result<Decoded, DecodeError> {
    let mut reader = png::Decoder::new(std::io::Cursor::new(png_bytes)).read_info()?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| DecodeError::Format("an image too large for this platform".into()))?;
    let mut buf = vec![0; size];
    let info = reader.next_frame(&mut buf)?;
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        return Err(DecodeError::Format(format!(
            "{:?} at {:?} bits",
            info.color_type, info.bit_depth
        )));
    }
    buf.truncate(info.buffer_size());
    Ok(Decoded {
        width: info.width,
        height: info.height,
        rgb: buf,
    })
}

/// [`decode_rgb`]'s bytes, with the error as text.
pub(crate) fn decode_png(png_bytes: &[u8]) -> Result<Vec<u8>, String> {
    decode_rgb(png_bytes)
        .map(|d| d.rgb)
        .map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decodes a PNG into (width, height, colour type, bytes).
    fn decode(bytes: &[u8]) -> (u32, u32, png::ColorType, Vec<u8>) {
        let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info.width, info.height, info.color_type, buf)
    }

    #[test]
    fn png_round_trips() {
        let size = 37u32;
        let rgb: Vec<u8> = (0..size * size * 3).map(|i| (i * 7 % 251) as u8).collect();
        let bytes = encode_png(&rgb, size).unwrap();
        let (w, h, colour, back) = decode(&bytes);
        assert_eq!((w, h, colour), (size, size, png::ColorType::Rgb));
        assert_eq!(back, rgb);
    }

    #[test]
    fn wrong_buffer_size_is_an_error() {
        assert!(matches!(
            encode_png(&[0u8; 10], 2),
            Err(RenderError::BufferSize {
                expected: 12,
                actual: 10
            })
        ));
        assert!(encode_png(&[], 0).is_err());
    }
}
