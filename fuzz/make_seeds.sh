#!/usr/bin/env bash
# Regenerates the committed seed corpora fuzz/corpus/<target>/ (deterministic; run it again
# after a change of the formats, then commit what changed). Needs python3, ffmpeg, protoc,
# opencv-doc (its example images) and the parity fixture (../shared/fixtures/parity-tiny, or
# SM4DEPTH_FIXTURE_DIR): the fixture's checkpoint.pth and model.safetensors are 6.7 MB each, so
# the seeds are small files cut from them (their real pickle, their real header, a few real
# tensors), plus hand-made edge cases. Files it does not write are kept: the inputs of fixed
# bugs (crash-*, slow-unit-*) and the inputs that bounded runs found (40-hex-digit names, added
# with libFuzzer's edge-coverage merge, see fuzz/README.md).
#   bash fuzz/make_seeds.sh
set -euo pipefail
cd "$(dirname "$0")/.."
fixture="${SM4DEPTH_FIXTURE_DIR:-../shared/fixtures/parity-tiny}"
images=/usr/share/doc/opencv-doc/examples/data
for f in "$fixture/checkpoint.pth" "$fixture/model.safetensors" "$images/baboon.jpg" \
         "$images/opencv-logo.png"; do
  [ -f "$f" ] || { echo "make_seeds: $f is missing" >&2; exit 1; }
done
for tool in python3 ffmpeg protoc; do
  command -v "$tool" >/dev/null || { echo "make_seeds: $tool is missing" >&2; exit 1; }
done
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# ---- real JPEG and PNG files, shrunk (ffmpeg: -bitexact keeps its version out of the files).
ff() { ffmpeg -v error -y -i "$1" -vf "scale=$2" -frames:v 1 -bitexact "${@:3}"; }
ff "$images/baboon.jpg" 32:32 -c:v mjpeg -pix_fmt yuvj420p -q:v 4 "$tmp/baboon_32x32_420.jpg"
ff "$images/baboon.jpg" 24:16 -c:v mjpeg -pix_fmt yuvj444p -q:v 2 "$tmp/baboon_24x16_444.jpg"
ff "$images/baboon.jpg" 20:12 -c:v mjpeg -pix_fmt yuvj422p -q:v 8 "$tmp/baboon_20x12_422.jpg"
# (No grey JPEG: ffmpeg's mjpeg encoder writes three components whatever -pix_fmt says.)
ff "$images/baboon.jpg" 24:24 -pix_fmt rgb24 "$tmp/baboon_24x24_rgb.png"
ff "$images/opencv-logo.png" 16:16 -pix_fmt rgba "$tmp/logo_16x16_rgba.png"
ff "$images/baboon.jpg" 16:12 -pix_fmt gray "$tmp/baboon_16x12_grey.png"
ff "$images/baboon.jpg" 8:8 -pix_fmt gray16be "$tmp/baboon_8x8_grey16.png"
ff "$images/baboon.jpg" 8:6 -pix_fmt rgb48be "$tmp/baboon_8x6_rgb48.png"
ff "$images/opencv-logo.png" 12:12 -pix_fmt pal8 "$tmp/logo_12x12_palette.png"
ff "$images/opencv-logo.png" 10:10 -pix_fmt ya8 "$tmp/logo_10x10_grey_alpha.png"

python3 - "$tmp" "$fixture" <<'PY'
import collections, json, os, struct, subprocess, sys, types, zipfile, zlib, pickle, io

tmp, fixture = sys.argv[1], sys.argv[2]
root = "fuzz/corpus"

def out(target, name, data):
    os.makedirs(f"{root}/{target}", exist_ok=True)
    with open(f"{root}/{target}/{name}", "wb") as f:
        f.write(data)

def read(path):
    with open(path, "rb") as f:
        return f.read()

# ---- image ---------------------------------------------------------------------------------
imgs = {n: read(f"{tmp}/{n}") for n in sorted(os.listdir(tmp))}
for n, b in imgs.items():
    out("image", n, b)
jpg, png = imgs["baboon_32x32_420.jpg"], imgs["baboon_24x24_rgb.png"]
out("image", "truncated_half.jpg", jpg[: len(jpg) // 2])
out("image", "truncated_no_iend.png", png[:-12])
out("image", "jpeg_soi_only.jpg", b"\xff\xd8\xff")
out("image", "png_signature_only.png", png[:8])
# Headers over the pixel limit: the guard must refuse them before a decoder runs.
def png_with_size(w, h):
    ihdr = png[12:29]
    ihdr = ihdr[:4] + struct.pack(">II", w, h) + ihdr[12:]
    return png[:12] + ihdr + struct.pack(">I", zlib.crc32(ihdr)) + png[33:]
out("image", "png_header_65535x65535.png", png_with_size(65535, 65535))
out("image", "png_header_2000x1000.png", png_with_size(2000, 1000))
sof = jpg.index(b"\xff\xc0")
out("image", "jpeg_header_65535x65535.jpg", jpg[: sof + 5] + b"\xff\xff\xff\xff" + jpg[sof + 9 :])
out("image", "jpeg_header_1x1.jpg", jpg[: sof + 5] + b"\x00\x01\x00\x01" + jpg[sof + 9 :])

# ---- request: DepthRequest protobufs, encoded by protoc from text format ---------------------
def esc(b):
    return "".join("\\%03o" % c for c in b)

def request(name, text):
    p = subprocess.run(
        ["protoc", "--proto_path=proto", "--encode=sm4depth.v1.DepthRequest",
         "sm4depth/v1/depth_service.proto"], input=text.encode(), capture_output=True, check=True)
    out("request", name, p.stdout)

k = "intrinsics { fx: 30 fy: 30 }"
request("jpeg_aligned_float32.pb", f'frame_id: 1 encoded: "{esc(jpg)}" {k} output_frame: ALIGNED')
request("jpeg_444_original_float16.pb",
        f'frame_id: 2 encoded: "{esc(imgs["baboon_24x16_444.jpg"])}" {k} depth_encoding: FLOAT16')
request("png_original_uint16_centre.pb",
        f'frame_id: 3 timestamp_us: 1000 encoded: "{esc(png)}" '
        'intrinsics { fx: 20 fy: 22 cx: 11.5 cy: 12.5 } depth_encoding: UINT16_MM '
        'include_bin_centers: true flip_tta: true timeout_us: 5000')
request("png_rgba_aligned.pb",
        f'encoded: "{esc(imgs["logo_16x16_rgba.png"])}" {k} output_frame: ALIGNED '
        'depth_encoding: UINT16_MM')
request("png_grey16_original.pb", f'encoded: "{esc(imgs["baboon_8x8_grey16.png"])}" '
        'intrinsics { fx: 8 fy: 8 }')
raw = bytes((i * 7) & 0xFF for i in range(8 * 6 * 3))
request("raw_rgb8_8x6.pb", f'raw {{ width: 8 height: 6 format: RGB8 data: "{esc(raw)}" }} '
        'intrinsics { fx: 8 fy: 8 } output_frame: ALIGNED')
padded = bytes((i * 5) & 0xFF for i in range(28 * 5))
request("raw_bgr8_8x5_stride28.pb",
        f'raw {{ width: 8 height: 5 format: BGR8 row_stride: 28 data: "{esc(padded)}" }} '
        'intrinsics { fx: 6 fy: 7 cx: 4 cy: 2 } depth_encoding: FLOAT16')
request("raw_over_pixel_limit.pb", f'raw {{ width: 5000 height: 1000 format: RGB8 }} {k}')
request("raw_answer_too_big.pb",
        f'raw {{ width: 1000 height: 1000 format: RGB8 }} intrinsics {{ fx: 900 fy: 900 }}')
request("raw_bad_stride.pb", f'raw {{ width: 8 height: 6 format: RGB8 row_stride: 3 }} {k}')
request("raw_no_format.pb", f'raw {{ width: 2 height: 2 data: "{esc(bytes(12))}" }} {k}')
request("png_header_65535x65535.pb",
        f'encoded: "{esc(png_with_size(65535, 65535))}" {k} output_frame: ALIGNED')
request("jpeg_truncated.pb", f'encoded: "{esc(jpg[: len(jpg) // 2])}" {k}')
request("no_intrinsics.pb", f'encoded: "{esc(jpg)}"')
request("zero_focal.pb", f'encoded: "{esc(jpg)}" intrinsics {{ fx: 0 fy: 30 }}')
request("huge_focal.pb", f'encoded: "{esc(jpg)}" intrinsics {{ fx: 1e300 fy: 1e300 }}')
request("window_outside.pb", f'encoded: "{esc(jpg)}" intrinsics {{ fx: 30 fy: 30 cx: -1e5 cy: 9 }}')
request("no_image.pb", f"{k}")
# Stable-video stream options: defaults, every field, and refused ones.
request("stabilize_both_defaults.pb",
        f'frame_id: 1 timestamp_us: 40000 encoded: "{esc(jpg)}" {k} '
        'stabilization { scale: true pixels: true }')
request("stabilize_scale_every_field.pb",
        f'encoded: "{esc(jpg)}" {k} stabilization {{ scale: true half_life_frames: 4 blend: 0.5 '
        'motion_threshold: 3 max_domain_divergence: 0.2 max_median_jump: 0.4 '
        'max_histogram_distance: 0.25 max_gap_us: 500000 }')
request("stabilize_neither_part.pb", f'encoded: "{esc(jpg)}" {k} stabilization {{ blend: 0.5 }}')
request("stabilize_bad_values.pb",
        f'encoded: "{esc(jpg)}" {k} stabilization {{ pixels: true half_life_frames: nan '
        'blend: 1 }')
request("empty.pb", "")

# ---- zip -----------------------------------------------------------------------------------
def zip_archive(entries, torch_layout=False, zip64=False, comment=b""):
    """A stored zip. torch_layout: as PyTorch's writer lays one out (flag 0x08 with a data
    descriptor, local sizes 0, an "FB" extra padding data to 64 bytes). zip64: every size and
    offset saturated in the 32-bit fields, the real values in ZIP64 extras and records."""
    body, central = bytearray(), bytearray()
    for name, data, method, flags in entries:
        n = name.encode()
        off = len(body)
        csize = usize = len(data)
        crc = zlib.crc32(data)
        if method == 8:
            c = zlib.compressobj(9, zlib.DEFLATED, -15)
            data = c.compress(data) + c.flush()
            csize = len(data)
        lflags = flags | (0x08 if torch_layout else 0)
        extra = b""
        if zip64:
            extra = struct.pack("<HHQQ", 1, 16, usize, csize)
        if torch_layout:
            pad = (64 - (off + 30 + len(n) + len(extra) + 4) % 64) % 64
            extra += b"FB" + struct.pack("<H", pad) + b"Z" * pad
        lsizes = (0, 0, 0) if torch_layout else (crc, csize, usize)
        if zip64 and not torch_layout:
            lsizes = (crc, 0xFFFFFFFF, 0xFFFFFFFF)
        body += struct.pack("<IHHHHHIIIHH", 0x04034B50, 45 if zip64 else 20, lflags, method, 0,
                            0x21, *lsizes, len(n), len(extra)) + n + extra + data
        if torch_layout:
            body += struct.pack("<IIII", 0x08074B50, crc, csize, usize)
        cextra = struct.pack("<HHQQQ", 1, 24, usize, csize, off) if zip64 else b""
        sz = (0xFFFFFFFF, 0xFFFFFFFF) if zip64 else (csize, usize)
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 45 if zip64 else 20,
                               45 if zip64 else 20, lflags, method, 0, 0x21, crc, sz[0], sz[1],
                               len(n), len(cextra), 0, 0, 0, 0,
                               0xFFFFFFFF if zip64 else off) + n + cextra
    cd_off = len(body)
    body += central
    count = len(entries)
    if zip64:
        z64 = len(body)
        body += struct.pack("<IQHHIIQQQQ", 0x06064B50, 44, 45, 45, 0, 0, count, count,
                            len(central), cd_off)
        body += struct.pack("<IIQI", 0x07064B50, 0, z64, 1)
        body += struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 0xFFFF, 0xFFFF, 0xFFFFFFFF,
                            0xFFFFFFFF, len(comment)) + comment
    else:
        body += struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, count, count, len(central), cd_off,
                            len(comment)) + comment
    return bytes(body)

ckpt = zipfile.ZipFile(f"{fixture}/checkpoint.pth")
real_pkl = ckpt.read("checkpoint/data.pkl")
names = ["checkpoint/data.pkl", "checkpoint/data/0", "checkpoint/data/1", "checkpoint/data/10",
         "checkpoint/version"]
cut = [(n, ckpt.read(n)[:256], 0, 0x800) for n in names]
out("zip", "torch_layout_cut.zip", zip_archive(cut, torch_layout=True))
out("zip", "plain_stored.zip", zip_archive([(n, d, 0, 0) for n, d, _, _ in cut]))
out("zip", "zip64.zip", zip_archive([(n, d, 0, 0) for n, d, _, _ in cut[:3]], zip64=True))
out("zip", "zip64_torch_layout.zip", zip_archive(cut[:2], torch_layout=True, zip64=True))
out("zip", "deflated_entry.zip", zip_archive([("a/data.pkl", b"\x80\x02}q\x00." * 20, 8, 0),
                                              ("a/data/0", bytes(16), 0, 0)]))
out("zip", "encrypted_entry.zip", zip_archive([("a/data.pkl", b"\x80\x02}.", 0, 1)]))
out("zip", "with_comment.zip", zip_archive(cut[:2], comment=b"made by fuzz/make_seeds.sh"))
out("zip", "empty_archive.zip", zip_archive([]))
out("zip", "empty_entry.zip", zip_archive([("x/version", b"", 0, 0)]))
z = io.BytesIO()
with zipfile.ZipFile(z, "w", zipfile.ZIP_STORED) as w:
    for name, data in [("archive/data.pkl", b"\x80\x02}q\x00."), ("archive/version", b"3\n")]:
        w.writestr(zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0)), data)
out("zip", "python_zipfile.zip", z.getvalue())

# ---- pickle: data.pkl files as torch.save writes them --------------------------------------
out("pickle", "parity_tiny_checkpoint_data.pkl", real_pkl)

# Stand-ins for torch, so that Python's own pickler writes the globals torch.save writes
# (pickle saves a function or class by module and name, checking sys.modules).
torch_mod = types.ModuleType("torch")
utils_mod = types.ModuleType("torch._utils")
sys.modules["torch"], sys.modules["torch._utils"] = torch_mod, utils_mod
torch_mod._utils = utils_mod
def _rebuild_tensor_v2(*a): pass
def _rebuild_parameter(*a): pass
for fn in (_rebuild_tensor_v2, _rebuild_parameter):
    fn.__module__, fn.__qualname__ = "torch._utils", fn.__name__
    setattr(utils_mod, fn.__name__, fn)
storage_types = {}
for t in ["Float", "Double", "Half", "BFloat16", "Long", "Int", "Short", "Char", "Byte", "Bool",
          "ComplexFloat"]:
    cls = type(f"{t}Storage", (), {"__module__": "torch"})
    setattr(torch_mod, cls.__name__, cls)
    storage_types[t] = cls

class Storage:
    def __init__(self, kind, key, numel):
        self.kind, self.key, self.numel = kind, key, numel

class Tensor:
    def __init__(self, storage, offset, size, stride, parameter=False):
        self.args = (storage, offset, tuple(size), tuple(stride), False,
                     collections.OrderedDict())
        self.parameter = parameter
    def __reduce__(self):
        inner = (_rebuild_tensor_v2, self.args)
        if not self.parameter:
            return inner
        return (_rebuild_parameter, (_Inner(inner), False, collections.OrderedDict()))

class _Inner:
    def __init__(self, r): self.r = r
    def __reduce__(self): return self.r

class TorchPickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", storage_types[obj.kind], obj.key, "cpu", obj.numel)
        return None

def dumps(obj, protocol=2):
    b = io.BytesIO()
    TorchPickler(b, protocol=protocol).dump(obj)
    return b.getvalue()

# The harness (pickle_fuzzer.cc) provides storages "0".."7" of 0, 1, 3, 8, 64, 256, 1024 and
# 4096 bytes.
def state_dict(prefix=""):
    sd = collections.OrderedDict()
    sd[prefix + "conv.weight"] = Tensor(Storage("Float", "7", 1024), 0, (4, 4, 8, 8),
                                        (256, 64, 8, 1))
    sd[prefix + "conv.bias"] = Tensor(Storage("Float", "4", 16), 12, (4,), (1,))
    sd[prefix + "norm.weight"] = Tensor(Storage("Half", "5", 128), 0, (16, 8), (1, 16))
    sd[prefix + "step"] = Tensor(Storage("Long", "3", 1), 0, (), ())
    sd[prefix + "index"] = Tensor(Storage("Int", "6", 256), 4, (2, 3, 4), (48, 16, 2))
    sd[prefix + "mask"] = Tensor(Storage("Bool", "2", 3), 1, (2,), (1,))
    sd[prefix + "empty"] = Tensor(Storage("Double", "0", 0), 0, (0, 5), (5, 1))
    sd[prefix + "bytes"] = Tensor(Storage("Byte", "1", 1), 0, (1, 1), (1, 1))
    sd[prefix + "bf16"] = Tensor(Storage("BFloat16", "5", 128), 2, (7,), (3,))
    sd[prefix + "short"] = Tensor(Storage("Short", "4", 32), 0, (32,), (1,))
    sd[prefix + "char"] = Tensor(Storage("Char", "4", 64), 0, (8, 8), (8, 1))
    sd[prefix + "broadcast"] = Tensor(Storage("Float", "4", 16), 0, (1 << 20, 4), (0, 1))
    sd._metadata = collections.OrderedDict([("", {"version": 1}), ("conv", {"version": 1})])
    return sd

out("pickle", "bare_state_dict.pkl", dumps(state_dict()))
out("pickle", "checkpoint_layout.pkl", dumps({
    "global_step": 123456, "model": state_dict("module."),
    "optimizer": {"state": {0: {"step": 10, "exp_avg": Tensor(Storage("Float", "7", 1024), 0,
                                                              (16, 16), (16, 1))}},
                  "param_groups": [{"lr": 1e-4, "betas": (0.9, 0.999), "amsgrad": False,
                                    "params": [0, 1, 2], "name": None, "flag": True}]}}))
param = collections.OrderedDict()
param["w"] = Tensor(Storage("Float", "6", 256), 0, (16, 16), (16, 1), parameter=True)
out("pickle", "rebuild_parameter.pkl", dumps(param))
out("pickle", "protocol4_stack_global.pkl", dumps(state_dict(), protocol=4))
out("pickle", "protocol5.pkl", dumps({"state_dict": state_dict(), "global_step": 1 << 40},
                                     protocol=5))
big = collections.OrderedDict()
big["far"] = Tensor(Storage("Float", "7", 1024), 1 << 40, (2,), (1,))
big["wide"] = Tensor(Storage("Float", "7", 1024), 0, (2, 3), (1 << 40, -1))
out("pickle", "large_integers.pkl", dumps(big))
out("pickle", "unknown_storage_type.pkl", dumps(collections.OrderedDict(
    [("z", Tensor(Storage("ComplexFloat", "7", 8), 0, (8,), (1,)))])))
class Hostile:  # what a malicious checkpoint holds: a call of a global off the allow-list
    def __init__(self, fn, arg): self.fn, self.arg = fn, arg
    def __reduce__(self): return (self.fn, (self.arg,))
out("pickle", "hostile_os_system.pkl", dumps({"model": Hostile(os.system, "true")}))
out("pickle", "hostile_eval_stack_global.pkl", dumps(Hostile(eval, "1+1"), protocol=4))
out("pickle", "missing_storage.pkl", dumps(collections.OrderedDict(
    [("m", Tensor(Storage("Float", "99", 4), 0, (4,), (1,)))])))
out("pickle", "storage_too_small.pkl", dumps(collections.OrderedDict(
    [("s", Tensor(Storage("Double", "4", 64), 0, (64,), (1,)))])))
out("pickle", "list_and_values.pkl", dumps({"model": state_dict(), "history": [1.5, -2, None,
                                            True, "x" * 300, (1, 2, 3), [[], {}]]}))
out("pickle", "truncated.pkl", dumps(state_dict())[:200])
out("pickle", "empty_dict.pkl", b"\x80\x02}q\x00.")

# ---- safetensors ---------------------------------------------------------------------------
st = read(f"{fixture}/model.safetensors")
hlen = struct.unpack("<Q", st[:8])[0]
header = json.loads(st[8 : 8 + hlen])
data = st[8 + hlen :]

def safetensors(hdr, payload, pad=True):
    text = json.dumps(hdr, separators=(",", ":")).encode()
    if pad:
        text += b" " * ((8 - (8 + len(text)) % 8) % 8)
    return struct.pack("<Q", len(text)) + text + payload

# A few real tensors (the smallest ones), re-laid out, with metadata.
small = [(k, v) for k, v in header.items() if k != "__metadata__" and
         v["data_offsets"][1] - v["data_offsets"][0] <= 256][:8]
hdr, payload = {"__metadata__": {"format": "pt", "source": "parity-tiny"}}, b""
for k, v in small:
    b, e = v["data_offsets"]
    hdr[k] = {"dtype": v["dtype"], "shape": v["shape"],
              "data_offsets": [len(payload), len(payload) + e - b]}
    payload += data[b:e]
out("safetensors", "parity_tiny_small_tensors.safetensors", safetensors(hdr, payload))
# The real header (every key of the network) with its data cut off: a truncated file.
out("safetensors", "parity_tiny_header_truncated.safetensors", st[: 8 + hlen + 64])
sizes = {"F32": 4, "F64": 8, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
         "U8": 1, "BOOL": 1}
hdr, payload = {}, b""
for i, (dt, shape) in enumerate([("F32", [2, 3]), ("F64", [2]), ("F16", [4, 1]),
                                 ("BF16", [3]), ("I64", []), ("I32", [1, 1, 2]), ("I16", [0]),
                                 ("I8", [5]), ("U8", [2, 2]), ("BOOL", [3])]):
    n = 1
    for s in shape:
        n *= s
    nbytes = n * sizes[dt]
    hdr[f"module.t{i}"] = {"dtype": dt, "shape": shape,
                           "data_offsets": [len(payload), len(payload) + nbytes]}
    payload += bytes((j * 13 + i) & 0xFF for j in range(nbytes))
out("safetensors", "every_dtype_module_prefix.safetensors", safetensors(hdr, payload))
out("safetensors", "empty_header.safetensors", safetensors({}, b""))
out("safetensors", "metadata_only.safetensors", safetensors({"__metadata__": {"a": "b"}}, b""))
out("safetensors", "unknown_dtype.safetensors", safetensors(
    {"x": {"dtype": "C64", "shape": [1], "data_offsets": [0, 8]}}, bytes(8)))
out("safetensors", "offsets_past_end.safetensors", safetensors(
    {"x": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}, bytes(8)))
out("safetensors", "big_shape.safetensors", safetensors(
    {"x": {"dtype": "F32", "shape": [1 << 40, 1 << 20], "data_offsets": [0, 0]}}, b""))
out("safetensors", "header_len_too_big.safetensors", b"\xff" * 8 + b"{}")
out("safetensors", "not_json.safetensors", struct.pack("<Q", 5) + b"{abc}")
out("safetensors", "shared_data_offsets.safetensors", safetensors(
    {"module.a": {"dtype": "U8", "shape": [1], "data_offsets": [0, 1]},
     "module.b": {"dtype": "U8", "shape": [1], "data_offsets": [0, 1]}}, b"\x01", pad=False))
PY
du -sh --apparent-size fuzz/corpus
for t in fuzz/corpus/*/; do
  echo "$(basename "$t"): $(find "$t" -type f | wc -l) files, $(du -sh --apparent-size "$t" | cut -f1)"
done
