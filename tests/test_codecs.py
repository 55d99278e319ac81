import io

import numpy as np
import pytest

from sfmap_format.codecs import (
    counts_to_depth,
    decode_depth_png,
    decode_image,
    decode_jpeg,
    depth_to_counts,
    encode_depth_png,
    encode_image,
    encode_jpeg,
    image_codec,
    image_size,
    jpeg_size,
    png_header,
)


def test_depth_counts_never_wrap_and_mark_invalid():
    depth = np.array([0.0, -1.0, np.nan, np.inf, 0.004, 0.01, 12.345, 655.35, 655.36, 1e6])
    counts = depth_to_counts(depth, 0.01)
    assert counts.tolist() == [0, 0, 0, 0, 0, 1, 1234, 65535, 0, 0]


def test_depth_png_round_trip_keeps_units():
    rng = np.random.default_rng(1)
    metres = rng.uniform(0.5, 80, (48, 64))
    metres[::7, ::5] = np.nan
    counts = depth_to_counts(metres, 0.005)
    data = encode_depth_png(counts)
    assert png_header(data)[:4] == (64, 48, 16, 0)
    back = counts_to_depth(decode_depth_png(data), 0.005)
    valid = np.isfinite(metres)
    assert np.isnan(back[~valid]).all()
    assert np.abs(back[valid] - metres[valid]).max() <= 0.0025 + 1e-6


def test_depth_png_refuses_8_bit():
    import io

    from PIL import Image
    buffer = io.BytesIO()
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(buffer, format="PNG")
    with pytest.raises(ValueError, match="16-bit"):
        decode_depth_png(buffer.getvalue())


def test_jpeg_round_trip_and_header_size():
    image = np.tile(np.linspace(0, 255, 64, dtype=np.uint8), (48, 1))
    data = encode_jpeg(np.dstack([image] * 3), quality=90)
    assert jpeg_size(data) == (64, 48)
    decoded = decode_jpeg(data)
    assert decoded.shape == (48, 64, 3)
    assert np.abs(decoded.astype(int)[..., 0] - image).mean() < 3


def test_decode_jpeg_refuses_png():
    with pytest.raises(ValueError):
        decode_jpeg(encode_depth_png(np.ones((4, 4), np.uint16)))


@pytest.mark.parametrize("codec", ["jpeg", "webp", "avif"])
def test_every_registered_codec_round_trips_and_is_told_by_its_signature(codec):
    ramp = np.tile(np.linspace(0, 255, 64, dtype=np.uint8), (48, 1))
    data = encode_image(np.dstack([ramp, ramp[::-1], ramp]), codec, quality=90)
    assert image_codec(data) == codec
    assert image_size(data) == (codec, 64, 48)
    decoded = decode_image(data)
    assert decoded.shape == (48, 64, 3)
    assert np.abs(decoded.astype(int)[..., 0] - ramp).mean() < 4
    grey = decode_image(encode_image(ramp, codec, quality=90))
    assert grey.shape == ((48, 64, 3) if codec == "webp" else (48, 64))  # WebP has no grey


def test_decoding_refuses_a_codec_it_was_not_asked_for_naming_both():
    avif = encode_image(np.zeros((8, 8), np.uint8), "avif")
    with pytest.raises(ValueError, match=r"not a JPEG stream \(found AVIF\)"):
        decode_jpeg(avif)
    with pytest.raises(ValueError, match="no known image signature"):
        decode_image(encode_depth_png(np.ones((4, 4), np.uint16)))
    with pytest.raises(ValueError, match="unknown image codec"):
        encode_image(np.zeros((8, 8), np.uint8), "jxl")


def test_animated_images_are_not_frames():
    from PIL import Image

    frames = [Image.fromarray(np.full((8, 8, 3), v, np.uint8)) for v in (0, 128)]
    buffer = io.BytesIO()
    frames[0].save(buffer, format="WEBP", save_all=True, append_images=frames[1:])
    assert image_codec(buffer.getvalue()) == "webp"
    with pytest.raises(ValueError, match="holds 2 images"):
        decode_image(buffer.getvalue())
