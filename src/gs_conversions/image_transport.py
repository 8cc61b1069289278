"""image_transport's compressed formats, as robots record them, without a ROS runtime.

- `compressed` (sensor_msgs/CompressedImage, `format` e.g. "rgb8; jpeg compressed bgr8",
  "bgr8; png compressed bgr8", or a bare "jpeg" / "png"): colour, decoded with OpenCV.
- `compressedDepth` (sensor_msgs/CompressedImage, `format` "16UC1; compressedDepth png" or,
  ROS 1 style, "16UC1; compressedDepth"): a 12-byte header (int32 compression format,
  float32 depthParam[2]) and a 16-bit PNG of millimetres; 32FC1 depth is the header's
  inverse-depth quantisation (depth = a / (value - b)) in a 16-bit PNG. RVL is refused.

Decoders raise rosmsg.MessageError (a counted reason), never a codec's own exception.
"""
from __future__ import annotations

import numpy as np

from gs_core.image_files import ImageFileError, declared_size, decode

from .names import IMAGE_TYPE
from .rosmsg import MAX_IMAGE_SIDE, MessageError, header, msg_class

COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
COMPRESSED_SUFFIX = "/compressed"
COMPRESSED_DEPTH_SUFFIX = "/compressedDepth"
DEPTH_HEADER = np.dtype([("format", "<i4"), ("a", "<f4"), ("b", "<f4")])      # 12 bytes
INV_DEPTH = 0


def _cv2():
    import cv2          # imported late: only compressed topics need it
    return cv2


def transport_of(topic: str) -> str:
    """'compressed', 'compressedDepth' or 'raw', from image_transport's topic suffix."""
    if topic.endswith(COMPRESSED_DEPTH_SUFFIX):
        return "compressedDepth"
    if topic.endswith(COMPRESSED_SUFFIX):
        return "compressed"
    return "raw"


def message_type_of(topic: str) -> str:
    return IMAGE_TYPE if transport_of(topic) == "raw" else COMPRESSED_IMAGE_TYPE


def _decode(data: bytes, flags: int, what: str) -> np.ndarray:
    try:
        width, height = declared_size(data)
    except ImageFileError as exc:
        raise MessageError("bad_compressed", f"{what}: {len(data)} bytes, {exc}") from exc
    if not (0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE):   # before decoding: a bomb is small
        raise MessageError("bad_size", f"{what} of {width}x{height} pixels")
    try:
        return decode(data, flags, MAX_IMAGE_SIDE)
    except ImageFileError as exc:
        raise MessageError("bad_compressed", f"{what} {exc}") from exc


def compressed_color_to_numpy(msg) -> np.ndarray:
    """H x W x 3 uint8 RGB from a `compressed` CompressedImage (jpeg or png; OpenCV decodes
    to BGR, as image_transport encodes an rgb8 image after converting it to bgr8)."""
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise MessageError("bad_encoding", f"a compressedDepth image ({msg.format!r}) on a colour topic")
    cv2 = _cv2()
    image = _decode(bytes(msg.data), cv2.IMREAD_COLOR, f"compressed colour ({msg.format!r})")
    return np.ascontiguousarray(image[:, :, ::-1])


def compressed_depth_to_numpy(msg) -> np.ndarray:
    """H x W float32 metres (0 = no reading) from a `compressedDepth` CompressedImage."""
    fmt = str(msg.format)
    encoding = fmt.split(";")[0].strip()
    if "compressedDepth" not in fmt:
        raise MessageError("bad_encoding", f"depth format {fmt!r} (want '16UC1; compressedDepth png')")
    if "rvl" in fmt.lower():
        raise MessageError("bad_encoding", f"depth format {fmt!r}: RVL is not supported (record png)")
    data = bytes(msg.data)
    if len(data) <= DEPTH_HEADER.itemsize:
        raise MessageError("bad_compressed", f"compressedDepth of {len(data)} bytes (a 12-byte header and a png)")
    config = np.frombuffer(data, dtype=DEPTH_HEADER, count=1)[0]
    raw = _decode(data[DEPTH_HEADER.itemsize:], _cv2().IMREAD_UNCHANGED, f"compressedDepth ({fmt!r})")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise MessageError("bad_compressed", f"compressedDepth png of {raw.dtype} x {raw.shape} (want 16-bit grey)")
    if encoding in ("16UC1", "mono16"):
        return raw.astype(np.float32) / np.float32(1000.0)
    if encoding == "32FC1":
        if int(config["format"]) != INV_DEPTH:
            raise MessageError("bad_compressed", f"32FC1 compressedDepth with format {int(config['format'])}")
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(config["a"]) / (raw.astype(np.float32) - np.float32(config["b"]))
        depth[(raw == 0) | ~np.isfinite(depth) | (depth < 0)] = 0.0
        return depth.astype(np.float32)
    raise MessageError("bad_encoding", f"compressedDepth of {encoding!r} (want 16UC1 or 32FC1)")


def compressed_color(rgb: np.ndarray, stamp_ns: int, frame_id: str, codec: str = "jpeg", quality: int = 95):
    """A CompressedImage as image_transport's `compressed` publisher makes it of an rgb8 image."""
    cv2 = _cv2()
    bgr = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[:, :, ::-1])
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if codec == "jpeg" else []
    ok, data = cv2.imencode(".jpg" if codec == "jpeg" else ".png", bgr, params)
    assert ok, codec
    return msg_class(COMPRESSED_IMAGE_TYPE)(header=header(stamp_ns, frame_id),
                                            format=f"rgb8; {codec} compressed bgr8", data=data.reshape(-1))


def compressed_depth(depth_m: np.ndarray, stamp_ns: int, frame_id: str):
    """A CompressedImage as image_transport's `compressedDepth` publisher makes it of a 16UC1 image."""
    millimetres = np.nan_to_num(np.asarray(depth_m, dtype=np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
    millimetres[(millimetres < 0) | (millimetres > 65535)] = 0.0
    ok, png = _cv2().imencode(".png", np.round(millimetres).astype(np.uint16))
    assert ok
    config = np.zeros(1, dtype=DEPTH_HEADER)
    config["format"] = INV_DEPTH
    data = np.concatenate([config.view(np.uint8), png.reshape(-1)])
    return msg_class(COMPRESSED_IMAGE_TYPE)(header=header(stamp_ns, frame_id), format="16UC1; compressedDepth png",
                                            data=data)


def image_to_numpy(msg, kind: str, transport: str = "raw") -> np.ndarray:
    """Colour (H x W x 3 uint8 RGB) or depth (H x W float32 m) of an Image or CompressedImage."""
    from .rosmsg import color_to_numpy, depth_to_numpy
    if transport == "raw":
        return color_to_numpy(msg) if kind == "color" else depth_to_numpy(msg)
    if kind == "color":
        return compressed_color_to_numpy(msg)
    if transport != "compressedDepth":
        raise MessageError("bad_encoding", f"depth over image_transport {transport!r} (want raw or compressedDepth)")
    return compressed_depth_to_numpy(msg)
