// Test-only writers for the file formats the loader reads: a pickle emitter with the opcodes
// torch.save uses (and the protocol-4 ones other writers use) and a stored zip archive. Used to
// build checkpoints the fixture does not contain: bare state dicts, hostile globals, other
// storage types, truncations.
#ifndef SM4DEPTH_TESTS_TORCH_ZIP_WRITER_H_
#define SM4DEPTH_TESTS_TORCH_ZIP_WRITER_H_

#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

namespace sm4depth::testing {

class PickleWriter {
 public:
  explicit PickleWriter(int protocol = 2);
  void Op(uint8_t op) { out_.push_back(static_cast<char>(op)); }
  void Raw(const std::string& bytes) { out_ += bytes; }
  void String(const std::string& s);  // BINUNICODE, or SHORT_BINUNICODE when short_strings
  void Int(int64_t v);                // BININT1/BININT2/BININT, or LONG1 beyond 32 bits
  void Global(const std::string& module, const std::string& name);  // GLOBAL or STACK_GLOBAL
  void Memoize();                     // BINPUT n, or MEMOIZE under protocol 4
  void Stop() { Op('.'); }
  const std::string& bytes() const { return out_; }
  bool short_strings = false;

 private:
  int protocol_;
  int memo_ = 0;
  std::string out_;
};

struct FakeTensor {
  std::string storage_type = "FloatStorage";
  int element_size = 4;
  std::vector<int64_t> shape;
  std::string data;  // raw little-endian bytes
};

struct TorchZipOptions {
  bool wrap_in_model = true;    // {"global_step", "model": OrderedDict} versus a bare dict
  bool module_prefix = true;    // "module." before every key
  int protocol = 2;
  std::string archive_name = "checkpoint";
  std::string extra_global;     // emit this "module name" global before the dict (hostile)
};

// A torch.save-style zip holding the tensors.
std::string BuildTorchZip(const std::vector<std::pair<std::string, FakeTensor>>& tensors,
                          const TorchZipOptions& options);

// A zip archive of stored (uncompressed) entries.
std::string BuildStoredZip(const std::vector<std::pair<std::string, std::string>>& entries);

}  // namespace sm4depth::testing

#endif  // SM4DEPTH_TESTS_TORCH_ZIP_WRITER_H_
