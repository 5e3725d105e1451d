#include "torch_zip_writer.h"

#include <cstring>

namespace sm4depth::testing {
namespace {

void Le(std::string* s, uint64_t v, int bytes) {
  for (int k = 0; k < bytes; ++k) s->push_back(static_cast<char>(v >> (8 * k)));
}

uint32_t Crc32(const std::string& data) {
  uint32_t crc = 0xFFFFFFFFu;
  for (unsigned char c : data) {
    crc ^= c;
    for (int k = 0; k < 8; ++k) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
  }
  return ~crc;
}

}  // namespace

PickleWriter::PickleWriter(int protocol) : protocol_(protocol) {
  Op(0x80);
  Op(static_cast<uint8_t>(protocol));
  if (protocol >= 4) {
    Op(0x95);  // FRAME with a length hint (readers may ignore it)
    Le(&out_, 0, 8);
    short_strings = true;
  }
}

void PickleWriter::String(const std::string& s) {
  if (short_strings && s.size() < 256) {
    Op(0x8c);
    Le(&out_, s.size(), 1);
  } else {
    Op('X');
    Le(&out_, s.size(), 4);
  }
  out_ += s;
}

void PickleWriter::Int(int64_t v) {
  if (v >= 0 && v < 256) {
    Op('K');
    Le(&out_, static_cast<uint64_t>(v), 1);
  } else if (v >= 0 && v < 65536) {
    Op('M');
    Le(&out_, static_cast<uint64_t>(v), 2);
  } else if (v >= INT32_MIN && v <= INT32_MAX) {
    Op('J');
    Le(&out_, static_cast<uint64_t>(static_cast<uint32_t>(v)), 4);
  } else {
    Op(0x8a);
    Le(&out_, 8, 1);
    Le(&out_, static_cast<uint64_t>(v), 8);
  }
}

void PickleWriter::Global(const std::string& module, const std::string& name) {
  if (protocol_ >= 4) {
    String(module);
    String(name);
    Op(0x93);
  } else {
    Op('c');
    out_ += module + "\n" + name + "\n";
  }
}

void PickleWriter::Memoize() {
  if (protocol_ >= 4) {
    Op(0x94);
  } else {
    Op('q');
    Le(&out_, static_cast<uint64_t>(memo_), 1);
  }
  ++memo_;
}

std::string BuildStoredZip(const std::vector<std::pair<std::string, std::string>>& entries) {
  std::string zip, central;
  for (const auto& [name, data] : entries) {
    const uint64_t offset = zip.size();
    const uint32_t crc = Crc32(data);
    Le(&zip, 0x04034b50, 4);
    Le(&zip, 20, 2);  // version needed
    Le(&zip, 0, 2);   // flags
    Le(&zip, 0, 2);   // stored
    Le(&zip, 0, 4);   // time, date
    Le(&zip, crc, 4);
    Le(&zip, data.size(), 4);
    Le(&zip, data.size(), 4);
    Le(&zip, name.size(), 2);
    Le(&zip, 0, 2);
    zip += name;
    zip += data;
    Le(&central, 0x02014b50, 4);
    Le(&central, 20, 2);
    Le(&central, 20, 2);
    Le(&central, 0, 2);
    Le(&central, 0, 2);
    Le(&central, 0, 4);
    Le(&central, crc, 4);
    Le(&central, data.size(), 4);
    Le(&central, data.size(), 4);
    Le(&central, name.size(), 2);
    Le(&central, 0, 2);  // extra
    Le(&central, 0, 2);  // comment
    Le(&central, 0, 2);  // disk
    Le(&central, 0, 2);  // internal attributes
    Le(&central, 0, 4);  // external attributes
    Le(&central, offset, 4);
    central += name;
  }
  const uint64_t cd_offset = zip.size();
  zip += central;
  Le(&zip, 0x06054b50, 4);
  Le(&zip, 0, 2);
  Le(&zip, 0, 2);
  Le(&zip, entries.size(), 2);
  Le(&zip, entries.size(), 2);
  Le(&zip, central.size(), 4);
  Le(&zip, cd_offset, 4);
  Le(&zip, 0, 2);
  return zip;
}

std::string BuildTorchZip(const std::vector<std::pair<std::string, FakeTensor>>& tensors,
                          const TorchZipOptions& options) {
  PickleWriter p(options.protocol);
  if (!options.extra_global.empty()) {
    size_t space = options.extra_global.find(' ');
    p.Global(options.extra_global.substr(0, space), options.extra_global.substr(space + 1));
    p.Op('0');  // POP: never reached by a restricted reader
  }
  if (options.wrap_in_model) {
    p.Op('}');
    p.Memoize();
    p.Op('(');
    p.String("global_step");
    p.Int(42);
    p.String("model");
  }
  p.Global("collections", "OrderedDict");
  p.Memoize();
  p.Op(')');
  p.Op('R');
  p.Memoize();
  p.Op('(');
  std::vector<std::pair<std::string, std::string>> entries;
  int key = 0;
  for (const auto& [name, t] : tensors) {
    p.String((options.module_prefix ? "module." : "") + name);
    p.Global("torch._utils", "_rebuild_tensor_v2");
    p.Op('(');
    p.Op('(');
    p.String("storage");
    p.Global("torch", t.storage_type);
    p.String(std::to_string(key));
    p.String("cpu");
    int64_t numel = 1;
    for (int64_t s : t.shape) numel *= s;
    p.Int(numel);
    p.Op('t');
    p.Op('Q');
    p.Int(0);
    p.Op('(');
    for (int64_t s : t.shape) p.Int(s);
    p.Op('t');
    p.Op('(');
    int64_t stride = 1;
    std::vector<int64_t> strides(t.shape.size());
    for (size_t d = t.shape.size(); d-- > 0;) {
      strides[d] = stride;
      stride *= t.shape[d];
    }
    for (int64_t s : strides) p.Int(s);
    p.Op('t');
    p.Op(options.protocol >= 4 ? 0x88 : 0x89);  // requires_grad: NEWTRUE / NEWFALSE
    p.Global("collections", "OrderedDict");
    p.Op(')');
    p.Op('R');
    p.Op('t');
    p.Op('R');
    entries.emplace_back(options.archive_name + "/data/" + std::to_string(key), t.data);
    ++key;
  }
  p.Op('u');
  if (options.wrap_in_model) p.Op('u');
  p.Stop();
  entries.insert(entries.begin(), {options.archive_name + "/data.pkl", p.bytes()});
  entries.emplace_back(options.archive_name + "/version", "3\n");
  return BuildStoredZip(entries);
}

}  // namespace sm4depth::testing
