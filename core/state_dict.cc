#include "state_dict.h"

#include <cerrno>
#include <cstring>
#include <fstream>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "sm4depth/atomic_file.h"
#include "zip_archive.h"

#include <nlohmann/json.hpp>

namespace sm4depth {

int DTypeSize(DType t) {
  switch (t) {
    case DType::kFloat64: case DType::kInt64: return 8;
    case DType::kFloat32: case DType::kInt32: return 4;
    case DType::kFloat16: case DType::kBFloat16: case DType::kInt16: return 2;
    case DType::kInt8: case DType::kUInt8: case DType::kBool: return 1;
  }
  return 1;
}

bool DTypeIsFloating(DType t) {
  return t == DType::kFloat32 || t == DType::kFloat64 || t == DType::kFloat16 ||
         t == DType::kBFloat16;
}

namespace {
struct DTypeName {
  DType dtype;
  const char* name;
};
constexpr DTypeName kSafetensorsNames[] = {
    {DType::kFloat32, "F32"}, {DType::kFloat64, "F64"}, {DType::kFloat16, "F16"},
    {DType::kBFloat16, "BF16"}, {DType::kInt64, "I64"}, {DType::kInt32, "I32"},
    {DType::kInt16, "I16"}, {DType::kInt8, "I8"}, {DType::kUInt8, "U8"}, {DType::kBool, "BOOL"},
};
}  // namespace

const char* DTypeSafetensorsName(DType t) {
  for (const auto& e : kSafetensorsNames) {
    if (e.dtype == t) return e.name;
  }
  return "?";
}

std::optional<DType> DTypeFromSafetensorsName(absl::string_view name) {
  for (const auto& e : kSafetensorsNames) {
    if (name == e.name) return e.dtype;
  }
  return std::nullopt;
}

const char* WeightsFormatName(WeightsFormat f) {
  return f == WeightsFormat::kTorchZip ? "torch-zip" : "safetensors";
}

int64_t TensorRecord::numel() const {
  int64_t n = 1;
  for (int64_t s : shape) n *= s;
  return n;
}

bool TensorRecord::is_contiguous() const {
  int64_t expected = 1;
  for (size_t d = shape.size(); d-- > 0;) {
    if (shape[d] != 1 && strides[d] != expected) return false;
    expected *= shape[d];
  }
  return true;
}

void TensorRecord::CopyContiguous(uint8_t* dst) const {
  const int64_t esize = DTypeSize(dtype);
  const int64_t n = numel();
  if (n == 0) return;
  const uint8_t* base = storage + storage_offset * esize;
  if (is_contiguous()) {
    std::memcpy(dst, base, static_cast<size_t>(n * esize));
    return;
  }
  std::vector<int64_t> idx(shape.size(), 0);
  for (int64_t i = 0; i < n; ++i) {
    int64_t off = 0;
    for (size_t d = 0; d < shape.size(); ++d) off += idx[d] * strides[d];
    std::memcpy(dst + i * esize, base + off * esize, static_cast<size_t>(esize));
    for (size_t d = shape.size(); d-- > 0;) {
      if (++idx[d] < shape[d]) break;
      idx[d] = 0;
    }
  }
}

std::string ShapeString(const std::vector<int64_t>& shape) {
  return absl::StrCat("[", absl::StrJoin(shape, ", "), "]");
}

const TensorRecord* StateDict::Find(const std::string& name) const {
  auto it = index_.find(name);
  return it == index_.end() ? nullptr : &tensors[it->second].second;
}

void StateDict::BuildIndex() {
  index_.clear();
  for (size_t i = 0; i < tensors.size(); ++i) index_[tensors[i].first] = i;
}

namespace {

// Every element a tensor can address must lie inside its storage.
absl::Status CheckExtent(const std::string& path, const std::string& name, const TensorRecord& t) {
  if (t.shape.size() > 8) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": tensor ", name, " has rank ",
                                                   t.shape.size()));
  }
  int64_t last = t.storage_offset;
  if (t.storage_offset < 0) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": tensor ", name, ": negative offset"));
  }
  bool empty = false;
  // TRAP: shapes and strides are each at most 2^40, but their products are not: a torch
  // pickle with size and stride (2^40, 2^40) overflowed int64 here (undefined behaviour;
  // wrapped, a tensor reaching far past its storage could pass); a 188-byte input to
  // fuzz/pickle_fuzzer shows it. Every product and sum is checked, and the bytes of the non-zero
  // dimensions must fit 63 bits too, so that numel() of an accepted tensor cannot overflow.
  bool overflow = false;
  int64_t bytes_bound = DTypeSize(t.dtype);
  for (size_t d = 0; d < t.shape.size(); ++d) {
    if (t.shape[d] < 0 || t.strides[d] < 0 || t.shape[d] > (int64_t{1} << 40) ||
        t.strides[d] > (int64_t{1} << 40)) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": tensor ", name, " has shape ",
                                                     ShapeString(t.shape), " and strides ",
                                                     ShapeString(t.strides)));
    }
    if (t.shape[d] == 0) {
      empty = true;
      continue;
    }
    int64_t span = 0;
    overflow |= __builtin_mul_overflow(bytes_bound, t.shape[d], &bytes_bound);
    overflow |= __builtin_mul_overflow(t.shape[d] - 1, t.strides[d], &span);
    overflow |= __builtin_add_overflow(last, span, &last);
  }
  int64_t end_bytes = 0;
  if (!empty) {
    overflow |= __builtin_add_overflow(last, 1, &end_bytes);
    overflow |= __builtin_mul_overflow(end_bytes, int64_t{DTypeSize(t.dtype)}, &end_bytes);
  }
  if (overflow) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": tensor ", name, " ", ShapeString(t.shape), " with strides ",
        ShapeString(t.strides), " and offset ", t.storage_offset, " is over 2^63 bytes"));
  }
  if (!empty) {
    const uint64_t end = static_cast<uint64_t>(end_bytes);
    if (end > t.storage_bytes) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": tensor ", name, " ", ShapeString(t.shape), " reaches byte ", end,
          " of a storage of ", t.storage_bytes, " bytes (truncated or corrupt file)"));
    }
  }
  return absl::OkStatus();
}

constexpr uint8_t kLegacyMagic[] = {0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20};

}  // namespace

absl::StatusOr<StateDict> ReadStateDict(const std::string& path) {
  auto file = MappedFile::Open(path);
  if (!file.ok()) return file.status();
  absl::string_view head = (*file)->view().substr(0, 16);
  absl::StatusOr<StateDict> dict;
  if (LooksLikeZip(head)) {
    dict = ReadTorchZipCheckpoint(*file);
  } else if (head.size() >= sizeof(kLegacyMagic) &&
             std::memcmp(head.data(), kLegacyMagic, sizeof(kLegacyMagic)) == 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": legacy (pre-1.6) torch.save format is not supported; re-save it in Python "
              "with torch.save(torch.load(path), new_path) under PyTorch >= 1.6, or convert it "
              "to safetensors"));
  } else if (head.size() >= 9 && head[8] == '{') {
    dict = ReadSafetensors(*file);
  } else if (head.size() < 9) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": file of ", (*file)->size(), " bytes is too short to be a checkpoint"));
  } else {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": not a checkpoint: neither a torch.save zip archive nor a safetensors file"));
  }
  if (!dict.ok()) return dict.status();
  if (dict->tensors.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": the checkpoint holds no tensors"));
  }
  bool all_prefixed = true;
  for (const auto& [name, t] : dict->tensors) {
    all_prefixed = all_prefixed && absl::StartsWith(name, "module.");
    if (absl::Status st = CheckExtent(path, name, t); !st.ok()) return st;
  }
  if (all_prefixed) {
    for (auto& [name, t] : dict->tensors) name = name.substr(std::strlen("module."));
    dict->stripped_module_prefix = true;
  }
  std::map<std::string, int> seen;
  for (const auto& [name, t] : dict->tensors) {
    if (++seen[name] > 1) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": key ", name, " appears twice"));
    }
  }
  dict->BuildIndex();
  return dict;
}

// ---- safetensors ---------------------------------------------------------------------------
// Why hand-written: the format is an 8-byte length, a JSON header and raw little-endian data;
// no Debian package reads it (the reference implementation is Hugging Face's Rust crate). The
// header (its length checked against the file) is parsed with nlohmann::json under the limits
// below, and every tensor's data_offsets are checked against the data and its dtype and shape
// before use.

namespace {

// Insertion-ordered: the tensors keep the order the file lists them in, and the writer keeps
// the order of the state dict.
using HeaderJson = nlohmann::ordered_json;

// A real header nests three levels (header, entry, shape); anything deeper is not safetensors.
constexpr int kMaxHeaderDepth = 8;

// nlohmann's parser has no nesting limit of its own. It is iterative, so deep nesting cannot
// overflow the stack, but a 100 MiB header of '[' would still build millions of nested values
// before failing. The parser callback below refuses nesting deeper than kMaxHeaderDepth the
// moment it opens, and a key repeated inside one object when the object closes: nlohmann keeps
// the last value silently, and a file that names a tensor twice is ambiguous (other readers may
// take the first). The callback throws to stop the parse; ParseHeader turns both this and
// nlohmann's parse_error into the message.
struct HeaderRefused {
  std::string why;
};

absl::StatusOr<HeaderJson> ParseHeader(absl::string_view text) {
  std::vector<size_t> keys_seen;  // per open object, innermost last
  auto check = [&keys_seen](int depth, nlohmann::json::parse_event_t event,
                            HeaderJson& parsed) {
    using Event = nlohmann::json::parse_event_t;
    switch (event) {
      case Event::object_start:
      case Event::array_start:
        // depth: the containers around this one (0 for the header object itself).
        if (depth > kMaxHeaderDepth) throw HeaderRefused{"nesting deeper than the limit"};
        if (event == Event::object_start) keys_seen.push_back(0);
        break;
      case Event::key: ++keys_seen.back(); break;
      case Event::object_end:
        // Members are stored by key: fewer of them than keys read means a key came twice.
        if (parsed.size() != keys_seen.back()) throw HeaderRefused{"duplicate key"};
        keys_seen.pop_back();
        break;
      default: break;
    }
    return true;
  };
  try {
    return HeaderJson::parse(text.begin(), text.end(), check);
  } catch (const HeaderRefused& e) {
    return absl::InvalidArgumentError(absl::StrCat("invalid JSON: ", e.why));
  } catch (const nlohmann::json::parse_error& e) {
    // what() is "[json.exception.parse_error.101] parse error at line 1, column 21: <why>"; the
    // byte offset says where, the reason follows. Its "last read" quotes the header, so it is
    // cut short: a hostile header must not make a 100 MiB error message.
    std::string why = e.what();
    const size_t colon = why.find(": ");
    if (colon != std::string::npos) why.erase(0, colon + 2);
    constexpr size_t kMaxWhy = 200;
    if (why.size() > kMaxWhy) why = absl::StrCat(why.substr(0, kMaxWhy), "...");
    return absl::InvalidArgumentError(absl::StrCat("invalid JSON at byte ", e.byte, ": ", why));
  } catch (const nlohmann::json::exception& e) {
    // TRAP (found by fuzz/safetensors_fuzzer.cc): parse_error is not nlohmann's only parse-time
    // exception. A number too large for a double ("461167236e4006430092...") throws
    // out_of_range.406, which escaped here and terminated the process.
    std::string why = e.what();
    constexpr size_t kMaxWhy = 200;
    if (why.size() > kMaxWhy) why = absl::StrCat(why.substr(0, kMaxWhy), "...");
    return absl::InvalidArgumentError(absl::StrCat("invalid JSON: ", why));
  }
}

// A JSON integer >= 0, exactly. nlohmann stores non-negative integers as uint64 (all of its
// range exact) and negative ones as int64 ("-0" among them); fractions and exponents ("3.0",
// "1e3") are floating point and refused, as is anything past uint64.
std::optional<uint64_t> NonNegativeInteger(const HeaderJson& v) {
  if (v.is_number_unsigned()) return v.get<uint64_t>();
  if (v.is_number_integer() && v.get<int64_t>() >= 0) {
    return static_cast<uint64_t>(v.get<int64_t>());
  }
  return std::nullopt;
}

}  // namespace

absl::StatusOr<StateDict> ReadSafetensors(std::shared_ptr<const MappedFile> file) {
  const std::string& path = file->path();
  const uint8_t* d = file->data();
  const uint64_t n = file->size();
  auto bad = [&](const std::string& what) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": bad safetensors file: ", what));
  };
  if (n < 8) return bad("shorter than its 8-byte header length");
  uint64_t header_len = 0;
  for (int k = 0; k < 8; ++k) header_len |= static_cast<uint64_t>(d[k]) << (8 * k);
  if (header_len > n - 8) {
    return bad(absl::StrCat("header of ", header_len, " bytes but the file has ", n - 8,
                            " after the length (truncated?)"));
  }
  if (header_len > (100u << 20)) return bad("header larger than 100 MiB");
  auto header =
      ParseHeader(absl::string_view(reinterpret_cast<const char*>(d + 8), header_len));
  if (!header.ok()) return bad(std::string(header.status().message()));
  if (!header->is_object()) return bad("header is not a JSON object");
  const uint8_t* data = d + 8 + header_len;
  const uint64_t data_size = n - 8 - header_len;

  StateDict out;
  out.format = WeightsFormat::kSafetensors;
  out.file = file;
  for (const auto& [name, entry] : header->items()) {
    if (name == "__metadata__") {
      if (!entry.is_object()) return bad("__metadata__ is not an object");
      for (const auto& [k, v] : entry.items()) {
        if (!v.is_string()) return bad("__metadata__ values must be strings");
        out.metadata[k] = v.get<std::string>();
      }
      // The training step `convert` keeps from the authors' checkpoint (a torch.save dict's
      // global_step): `info` showed it for the .pth and not for the safetensors made from it,
      // and a second conversion dropped it.
      if (auto step = out.metadata.find("global_step"); step != out.metadata.end()) {
        int64_t v = 0;
        if (absl::SimpleAtoi(step->second, &v)) out.global_step = v;
      }
      continue;
    }
    // find() on a value that is not an object finds nothing (end()); is_object() is checked
    // first all the same.
    if (!entry.is_object()) {
      return bad(absl::StrCat("entry ", name, " lacks dtype, shape or data_offsets"));
    }
    const auto dtype = entry.find("dtype"), shape = entry.find("shape"),
               offsets = entry.find("data_offsets");
    if (dtype == entry.end() || !dtype->is_string() || shape == entry.end() ||
        !shape->is_array() || offsets == entry.end() || !offsets->is_array() ||
        offsets->size() != 2) {
      return bad(absl::StrCat("entry ", name, " lacks dtype, shape or data_offsets"));
    }
    const std::string& dtype_name = dtype->get_ref<const std::string&>();
    auto dt = DTypeFromSafetensorsName(dtype_name);
    if (!dt) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": tensor ", name, " has dtype ", dtype_name,
          ", which the loader does not know (known: F32, F64, F16, BF16, I64, I32, I16, I8, U8, "
          "BOOL)"));
    }
    TensorRecord t;
    t.dtype = *dt;
    for (const HeaderJson& s : *shape) {
      const std::optional<uint64_t> size = NonNegativeInteger(s);
      if (!size || *size > (uint64_t{1} << 40)) {
        return bad(absl::StrCat("entry ", name, " has a bad shape"));
      }
      t.shape.push_back(static_cast<int64_t>(*size));
    }
    if (t.shape.size() > 8) return bad(absl::StrCat("entry ", name, " has rank > 8"));
    // TRAP: each dimension is at most 2^40, but their product (numel(), the strides below, the
    // byte count) overflowed int64 for a shape such as [219902325534, 71048576], which is
    // undefined behaviour (found by fuzz/safetensors_fuzzer); wrapped, a huge tensor could
    // claim 0 bytes. Bound the bytes of the non-zero dimensions first: no file comes near 2^63.
    int64_t bytes_bound = DTypeSize(t.dtype);
    for (int64_t s : t.shape) {
      if (s != 0 && __builtin_mul_overflow(bytes_bound, s, &bytes_bound)) {
        return bad(
            absl::StrCat("entry ", name, " has shape ", ShapeString(t.shape), ", over 2^63 bytes"));
      }
    }
    t.strides.assign(t.shape.size(), 1);
    for (size_t k = t.shape.size(); k-- > 1;) t.strides[k - 1] = t.strides[k] * t.shape[k];
    const std::optional<uint64_t> b = NonNegativeInteger((*offsets)[0]),
                                  e = NonNegativeInteger((*offsets)[1]);
    if (!b || !e || *e < *b) return bad(absl::StrCat("entry ", name, " has bad data_offsets"));
    const uint64_t begin = *b, end = *e;
    if (end > data_size) {
      return bad(absl::StrCat("entry ", name, " ends at byte ", end, " of ", data_size,
                              " data bytes (truncated?)"));
    }
    uint64_t expect = static_cast<uint64_t>(t.numel()) * DTypeSize(t.dtype);
    if (end - begin != expect) {
      return bad(absl::StrCat("entry ", name, " ", ShapeString(t.shape), " ", dtype_name,
                              " needs ", expect, " bytes, data_offsets span ", end - begin));
    }
    t.storage = data + begin;
    t.storage_bytes = end - begin;
    out.tensors.emplace_back(name, std::move(t));
  }
  return out;
}

absl::Status WriteSafetensors(const StateDict& dict, const std::string& path,
                              const std::map<std::string, std::string>& metadata) {
  HeaderJson header = HeaderJson::object();
  if (!metadata.empty()) {
    HeaderJson meta = HeaderJson::object();
    for (const auto& [k, v] : metadata) meta[k] = v;
    header["__metadata__"] = std::move(meta);
  }
  uint64_t offset = 0;
  for (const auto& [name, t] : dict.tensors) {
    uint64_t bytes = static_cast<uint64_t>(t.numel()) * DTypeSize(t.dtype);
    header[name] = {{"dtype", DTypeSafetensorsName(t.dtype)},
                    {"shape", t.shape},
                    {"data_offsets", {offset, offset + bytes}}};
    offset += bytes;
  }
  std::string text;
  try {
    text = header.dump();
  } catch (const nlohmann::json::type_error& e) {
    // dump() refuses strings that are not UTF-8 (a name from a torch.save pickle can be any
    // bytes), and the reader would refuse the header: fail here instead of writing that file.
    return absl::InvalidArgumentError(absl::StrCat(
        "cannot write ", path, ": a tensor name or metadata value is not UTF-8 (", e.what(), ")"));
  }
  // The data section starts 8-byte aligned, as the reference implementation writes it.
  while ((8 + text.size()) % 8 != 0) text.push_back(' ');
  if (absl::Status st = CheckWritable(path); !st.ok()) return st;
  const std::string tmp = TemporaryPathFor(path);
  {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    if (!f) return WriteError(path, errno);
    // errno right after the write that failed (ENOSPC: the disk is full); later calls may
    // change it.
    int err = 0;
    auto put = [&](const void* data, size_t n) {
      if (err != 0) return;
      errno = 0;
      f.write(static_cast<const char*>(data), static_cast<std::streamsize>(n));
      if (!f) err = errno != 0 ? errno : EIO;
    };
    uint8_t len[8];
    for (int k = 0; k < 8; ++k) len[k] = static_cast<uint8_t>(text.size() >> (8 * k));
    put(len, 8);
    put(text.data(), text.size());
    std::vector<uint8_t> buf;
    for (const auto& [name, t] : dict.tensors) {
      if (err != 0) break;
      buf.resize(static_cast<size_t>(t.numel()) * DTypeSize(t.dtype));
      t.CopyContiguous(buf.data());
      put(buf.data(), buf.size());
    }
    if (err == 0) {
      errno = 0;
      f.flush();
      if (!f) err = errno != 0 ? errno : EIO;
    }
    if (err == 0) {
      errno = 0;
      f.close();
      if (!f) err = errno != 0 ? errno : EIO;
    }
    if (err != 0) {
      std::remove(tmp.c_str());
      return WriteError(path, err);
    }
  }
  return CommitTemporary(tmp, path);
}

}  // namespace sm4depth
