// The torch.save zip format and a restricted unpickler written for it.
//
// The pickle in `<name>/data.pkl` is interpreted, never executed: the only globals it may name
// are the handful MODEL.md lists (OrderedDict, the two tensor-rebuild functions and the storage
// types); any other global is refused where it appears, before anything is called. Tensors
// become TensorRecords pointing into the mapped `<name>/data/<key>` entries; their bytes are
// not read here (the optimizer's state is parsed but its data is never touched).
//
// Why hand-written: no C++ library refuses pickle globals the way this allow-list must. A
// general unpickler (Python's, or a port of it) resolves a global by importing and calling it,
// which is exactly how a hostile checkpoint runs code; LibTorch's own reader
// (torch::pickle_load) accepts far more than a state dict needs and is not designed as a
// security boundary. What torch.save writes is a small, fixed subset (pickle protocol 2) and the
// checkpoint tests feed it hostile files; it is a fuzzing target of the hardening work.
#include <cstring>
#include <deque>
#include <memory>
#include <string>
#include <unordered_map>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "state_dict.h"
#include "zip_archive.h"

namespace sm4depth {
namespace {

// Every opcode of pickle protocols 0-5, so that a refused one is named in the error.
const char* OpcodeName(uint8_t op) {
  switch (op) {
    case '(': return "MARK";
    case '.': return "STOP";
    case '0': return "POP";
    case '2': return "DUP";
    case 'F': return "FLOAT";
    case 'I': return "INT";
    case 'J': return "BININT";
    case 'K': return "BININT1";
    case 'L': return "LONG";
    case 'M': return "BININT2";
    case 'N': return "NONE";
    case 'P': return "PERSID";
    case 'Q': return "BINPERSID";
    case 'R': return "REDUCE";
    case 'S': return "STRING";
    case 'T': return "BINSTRING";
    case 'U': return "SHORT_BINSTRING";
    case 'V': return "UNICODE";
    case 'X': return "BINUNICODE";
    case 'a': return "APPEND";
    case 'b': return "BUILD";
    case 'c': return "GLOBAL";
    case 'd': return "DICT";
    case '}': return "EMPTY_DICT";
    case 'e': return "APPENDS";
    case 'g': return "GET";
    case 'h': return "BINGET";
    case 'i': return "INST";
    case 'j': return "LONG_BINGET";
    case 'l': return "LIST";
    case ']': return "EMPTY_LIST";
    case 'o': return "OBJ";
    case 'p': return "PUT";
    case 'q': return "BINPUT";
    case 'r': return "LONG_BINPUT";
    case 's': return "SETITEM";
    case 't': return "TUPLE";
    case ')': return "EMPTY_TUPLE";
    case 'u': return "SETITEMS";
    case 'G': return "BINFLOAT";
    case 0x80: return "PROTO";
    case 0x81: return "NEWOBJ";
    case 0x82: return "EXT1";
    case 0x83: return "EXT2";
    case 0x84: return "EXT4";
    case 0x85: return "TUPLE1";
    case 0x86: return "TUPLE2";
    case 0x87: return "TUPLE3";
    case 0x88: return "NEWTRUE";
    case 0x89: return "NEWFALSE";
    case 0x8a: return "LONG1";
    case 0x8b: return "LONG4";
    case 0x8c: return "SHORT_BINUNICODE";
    case 0x8d: return "BINUNICODE8";
    case 0x8e: return "BINBYTES8";
    case 0x8f: return "EMPTY_SET";
    case 0x90: return "ADDITEMS";
    case 0x91: return "FROZENSET";
    case 0x92: return "NEWOBJ_EX";
    case 0x93: return "STACK_GLOBAL";
    case 0x94: return "MEMOIZE";
    case 0x95: return "FRAME";
    case 0x96: return "BYTEARRAY8";
    case 0x97: return "NEXT_BUFFER";
    case 0x98: return "READONLY_BUFFER";
    case 'B': return "BINBYTES";
    case 'C': return "SHORT_BINBYTES";
    default: return nullptr;
  }
}

struct StorageType {
  const char* name;
  DType dtype;
};
constexpr StorageType kStorageTypes[] = {
    {"FloatStorage", DType::kFloat32}, {"DoubleStorage", DType::kFloat64},
    {"HalfStorage", DType::kFloat16},  {"BFloat16Storage", DType::kBFloat16},
    {"LongStorage", DType::kInt64},    {"IntStorage", DType::kInt32},
    {"ShortStorage", DType::kInt16},   {"CharStorage", DType::kInt8},
    {"ByteStorage", DType::kUInt8},    {"BoolStorage", DType::kBool},
};

enum class Callable { kNone, kOrderedDict, kRebuildTensorV2, kRebuildParameter, kStorageType };

struct Value {
  enum class Kind { kNone, kBool, kInt, kFloat, kString, kTuple, kList, kDict, kGlobal, kStorage,
                    kTensor };
  Kind kind = Kind::kNone;
  bool b = false;
  int64_t i = 0;
  double f = 0;
  std::string s;                               // string; global's qualified name
  std::vector<Value*> items;                   // tuple, list
  std::vector<std::pair<Value*, Value*>> dict; // insertion order
  Callable callable = Callable::kNone;         // global
  DType dtype = DType::kFloat32;               // global storage type, storage, tensor
  std::string storage_key;                     // storage
  int64_t storage_numel = 0;                   // storage
  const Value* storage = nullptr;              // tensor
  TensorRecord tensor;                         // tensor (storage pointer filled at the end)
};

const char* KindName(Value::Kind k) {
  switch (k) {
    case Value::Kind::kNone: return "None";
    case Value::Kind::kBool: return "bool";
    case Value::Kind::kInt: return "int";
    case Value::Kind::kFloat: return "float";
    case Value::Kind::kString: return "str";
    case Value::Kind::kTuple: return "tuple";
    case Value::Kind::kList: return "list";
    case Value::Kind::kDict: return "dict";
    case Value::Kind::kGlobal: return "global";
    case Value::Kind::kStorage: return "storage";
    case Value::Kind::kTensor: return "tensor";
  }
  return "?";
}

class RestrictedUnpickler {
 public:
  RestrictedUnpickler(absl::string_view data, std::string where)
      : d_(reinterpret_cast<const uint8_t*>(data.data())), n_(data.size()),
        where_(std::move(where)) {}

  absl::StatusOr<Value*> Run() {
    while (true) {
      if (pos_ >= n_) return Fail("pickle ends without STOP (truncated?)");
      op_pos_ = pos_;
      uint8_t op = d_[pos_++];
      absl::Status st = Step(op);
      if (!st.ok()) return st;
      if (stopped_) break;
    }
    if (stack_.size() != 1) return Fail("pickle leaves a malformed stack at STOP");
    return stack_.back();
  }

 private:
  absl::Status Fail(absl::string_view msg) const {
    return absl::InvalidArgumentError(
        absl::StrCat(where_, ": ", msg, " (pickle offset ", op_pos_, ")"));
  }

  Value* New(Value::Kind kind) {
    arena_.emplace_back();
    arena_.back().kind = kind;
    return &arena_.back();
  }

  absl::Status Need(size_t bytes) const {
    if (n_ - pos_ < bytes) return Fail("pickle truncated inside an opcode");
    return absl::OkStatus();
  }
  uint64_t ReadLE(int bytes) {
    uint64_t v = 0;
    for (int k = 0; k < bytes; ++k) v |= static_cast<uint64_t>(d_[pos_ + k]) << (8 * k);
    pos_ += bytes;
    return v;
  }

  absl::StatusOr<Value*> Pop() {
    if (stack_.empty() || (!marks_.empty() && stack_.size() <= marks_.back())) {
      return Fail("pickle pops an empty stack");
    }
    Value* v = stack_.back();
    stack_.pop_back();
    return v;
  }
  absl::StatusOr<std::vector<Value*>> PopMark() {
    if (marks_.empty()) return Fail("pickle has no MARK to pop to");
    size_t m = marks_.back();
    marks_.pop_back();
    std::vector<Value*> items(stack_.begin() + m, stack_.end());
    stack_.resize(m);
    return items;
  }
  absl::Status Push(Value* v) {
    if (stack_.size() >= kMaxStack) return Fail("pickle stack deeper than the limit");
    stack_.push_back(v);
    return absl::OkStatus();
  }
  absl::Status PushString(size_t len) {
    if (absl::Status st = Need(len); !st.ok()) return st;
    Value* v = New(Value::Kind::kString);
    v->s.assign(reinterpret_cast<const char*>(d_ + pos_), len);
    pos_ += len;
    return Push(v);
  }
  absl::Status PushInt(int64_t i) {
    Value* v = New(Value::Kind::kInt);
    v->i = i;
    return Push(v);
  }
  absl::Status Put(uint64_t idx) {
    if (stack_.empty()) return Fail("memo put with an empty stack");
    if (idx > kMaxMemo) return Fail("memo index beyond the limit");
    memo_[idx] = stack_.back();
    return absl::OkStatus();
  }
  absl::Status Get(uint64_t idx) {
    auto it = memo_.find(idx);
    if (it == memo_.end()) return Fail("memo get of an unset index");
    return Push(it->second);
  }

  absl::Status Global(const std::string& module, const std::string& name) {
    Value* v = New(Value::Kind::kGlobal);
    v->s = absl::StrCat(module, ".", name);
    if (module == "collections" && name == "OrderedDict") {
      v->callable = Callable::kOrderedDict;
    } else if (module == "torch._utils" && name == "_rebuild_tensor_v2") {
      v->callable = Callable::kRebuildTensorV2;
    } else if (module == "torch._utils" && name == "_rebuild_parameter") {
      v->callable = Callable::kRebuildParameter;
    } else if (module == "torch") {
      for (const StorageType& t : kStorageTypes) {
        if (name == t.name) {
          v->callable = Callable::kStorageType;
          v->dtype = t.dtype;
        }
      }
      if (v->callable == Callable::kNone && absl::EndsWith(name, "Storage")) {
        return Fail(absl::StrCat("unsupported tensor dtype: storage type torch.", name,
                                 " (known: Float, Double, Half, BFloat16, Long, Int, Short, "
                                 "Char, Byte, Bool)"));
      }
    }
    if (v->callable == Callable::kNone) {
      return Fail(absl::StrCat("pickle global '", module, ".", name,
                               "' is not on the allow-list (collections.OrderedDict, "
                               "torch._utils._rebuild_tensor_v2, torch._utils._rebuild_parameter, "
                               "torch.*Storage); refusing to load this file"));
    }
    return Push(v);
  }

  absl::StatusOr<std::vector<int64_t>> IntTuple(const Value* v, const char* what) const {
    if (v->kind != Value::Kind::kTuple) return Fail(absl::StrCat(what, " is not a tuple"));
    std::vector<int64_t> out;
    for (const Value* x : v->items) {
      if (x->kind != Value::Kind::kInt) return Fail(absl::StrCat(what, " holds a non-integer"));
      out.push_back(x->i);
    }
    return out;
  }

  absl::Status Reduce() {
    auto args = Pop();
    if (!args.ok()) return args.status();
    auto fn = Pop();
    if (!fn.ok()) return fn.status();
    if ((*fn)->kind != Value::Kind::kGlobal) return Fail("REDUCE on a value that is not a global");
    if ((*args)->kind != Value::Kind::kTuple) return Fail("REDUCE with non-tuple arguments");
    const std::vector<Value*>& a = (*args)->items;
    switch ((*fn)->callable) {
      case Callable::kOrderedDict:
        if (!a.empty()) return Fail("OrderedDict called with arguments");
        return Push(New(Value::Kind::kDict));
      case Callable::kRebuildTensorV2: {
        // (storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])
        if (a.size() < 6 || a.size() > 7) return Fail("_rebuild_tensor_v2 with bad arguments");
        if (a[0]->kind != Value::Kind::kStorage) return Fail("_rebuild_tensor_v2 without storage");
        if (a[1]->kind != Value::Kind::kInt) return Fail("_rebuild_tensor_v2 with bad offset");
        auto size = IntTuple(a[2], "tensor size");
        if (!size.ok()) return size.status();
        auto stride = IntTuple(a[3], "tensor stride");
        if (!stride.ok()) return stride.status();
        if (size->size() != stride->size()) return Fail("tensor size and stride differ in rank");
        Value* t = New(Value::Kind::kTensor);
        t->storage = a[0];
        t->dtype = a[0]->dtype;
        t->tensor.dtype = a[0]->dtype;
        t->tensor.shape = *size;
        t->tensor.strides = *stride;
        t->tensor.storage_offset = a[1]->i;
        return Push(t);
      }
      case Callable::kRebuildParameter:
        // (tensor, requires_grad, backward_hooks): the tensor itself.
        if (a.size() != 3 || a[0]->kind != Value::Kind::kTensor) {
          return Fail("_rebuild_parameter with bad arguments");
        }
        return Push(a[0]);
      case Callable::kStorageType:
        return Fail(absl::StrCat("REDUCE calls storage type ", (*fn)->s, " (not allowed)"));
      case Callable::kNone:
        break;
    }
    return Fail("REDUCE on a global that is not callable");
  }

  absl::Status PersistentLoad() {
    auto pid = Pop();
    if (!pid.ok()) return pid.status();
    const Value* p = *pid;
    // ("storage", storage_type, key, location, numel)
    if (p->kind != Value::Kind::kTuple || p->items.size() != 5 ||
        p->items[0]->kind != Value::Kind::kString || p->items[0]->s != "storage" ||
        p->items[1]->kind != Value::Kind::kGlobal ||
        p->items[1]->callable != Callable::kStorageType ||
        p->items[2]->kind != Value::Kind::kString || p->items[4]->kind != Value::Kind::kInt) {
      return Fail("persistent id is not a ('storage', type, key, location, numel) tuple");
    }
    Value* s = New(Value::Kind::kStorage);
    s->dtype = p->items[1]->dtype;
    s->storage_key = p->items[2]->s;
    s->storage_numel = p->items[4]->i;
    if (s->storage_numel < 0) return Fail("negative storage size");
    return Push(s);
  }

  absl::Status SetItems(Value* dict, const std::vector<Value*>& kv) {
    if (dict->kind != Value::Kind::kDict) return Fail("SETITEM(S) on a value that is not a dict");
    if (kv.size() % 2 != 0) return Fail("SETITEMS with an odd number of values");
    for (size_t k = 0; k < kv.size(); k += 2) dict->dict.emplace_back(kv[k], kv[k + 1]);
    return absl::OkStatus();
  }

  absl::Status Step(uint8_t op) {
    switch (op) {
      case 0x80: {  // PROTO
        if (absl::Status st = Need(1); !st.ok()) return st;
        uint8_t proto = d_[pos_++];
        if (proto < 2 || proto > 5) return Fail(absl::StrCat("pickle protocol ", proto));
        return absl::OkStatus();
      }
      case 0x95:  // FRAME: a length hint only.
        if (absl::Status st = Need(8); !st.ok()) return st;
        pos_ += 8;
        return absl::OkStatus();
      case '}': return Push(New(Value::Kind::kDict));
      case ']': return Push(New(Value::Kind::kList));
      case ')': return Push(New(Value::Kind::kTuple));
      case '(':
        if (marks_.size() >= kMaxStack) return Fail("too many MARKs");
        marks_.push_back(stack_.size());
        return absl::OkStatus();
      case 't': {
        auto items = PopMark();
        if (!items.ok()) return items.status();
        Value* t = New(Value::Kind::kTuple);
        t->items = std::move(*items);
        return Push(t);
      }
      case 0x85: case 0x86: case 0x87: {  // TUPLE1..3
        size_t count = op - 0x84;
        Value* t = New(Value::Kind::kTuple);
        t->items.resize(count);
        for (size_t k = count; k-- > 0;) {
          auto v = Pop();
          if (!v.ok()) return v.status();
          t->items[k] = *v;
        }
        return Push(t);
      }
      case 'X': {
        if (absl::Status st = Need(4); !st.ok()) return st;
        return PushString(ReadLE(4));
      }
      case 0x8c: {
        if (absl::Status st = Need(1); !st.ok()) return st;
        return PushString(ReadLE(1));
      }
      case 'J': {
        if (absl::Status st = Need(4); !st.ok()) return st;
        return PushInt(static_cast<int32_t>(ReadLE(4)));
      }
      case 'K': {
        if (absl::Status st = Need(1); !st.ok()) return st;
        return PushInt(static_cast<int64_t>(ReadLE(1)));
      }
      case 'M': {
        if (absl::Status st = Need(2); !st.ok()) return st;
        return PushInt(static_cast<int64_t>(ReadLE(2)));
      }
      case 0x8a: {  // LONG1: little-endian two's complement of n bytes
        if (absl::Status st = Need(1); !st.ok()) return st;
        int len = d_[pos_++];
        if (len > 8) return Fail("LONG1 integer wider than 64 bits");
        if (absl::Status st = Need(len); !st.ok()) return st;
        uint64_t v = ReadLE(len);
        if (len > 0 && len < 8 && (v >> (8 * len - 1)) & 1) v |= ~uint64_t{0} << (8 * len);
        return PushInt(static_cast<int64_t>(v));
      }
      case 'G': {  // BINFLOAT: big-endian double
        if (absl::Status st = Need(8); !st.ok()) return st;
        uint64_t bits = 0;
        for (int k = 0; k < 8; ++k) bits = (bits << 8) | d_[pos_ + k];
        pos_ += 8;
        Value* v = New(Value::Kind::kFloat);
        std::memcpy(&v->f, &bits, 8);
        return Push(v);
      }
      case 'N': return Push(New(Value::Kind::kNone));
      case 0x88: case 0x89: {
        Value* v = New(Value::Kind::kBool);
        v->b = op == 0x88;
        return Push(v);
      }
      case 'q': {
        if (absl::Status st = Need(1); !st.ok()) return st;
        return Put(ReadLE(1));
      }
      case 'r': {
        if (absl::Status st = Need(4); !st.ok()) return st;
        return Put(ReadLE(4));
      }
      case 0x94: return Put(memo_.size());
      case 'h': {
        if (absl::Status st = Need(1); !st.ok()) return st;
        return Get(ReadLE(1));
      }
      case 'j': {
        if (absl::Status st = Need(4); !st.ok()) return st;
        return Get(ReadLE(4));
      }
      case 'c': {  // GLOBAL "module\nname\n"
        std::string parts[2];
        for (std::string& part : parts) {
          size_t start = pos_;
          while (pos_ < n_ && d_[pos_] != '\n' && pos_ - start < 256) ++pos_;
          if (pos_ >= n_ || d_[pos_] != '\n') return Fail("GLOBAL name unterminated");
          part.assign(reinterpret_cast<const char*>(d_ + start), pos_ - start);
          ++pos_;
        }
        return Global(parts[0], parts[1]);
      }
      case 0x93: {  // STACK_GLOBAL
        auto name = Pop();
        if (!name.ok()) return name.status();
        auto module = Pop();
        if (!module.ok()) return module.status();
        if ((*name)->kind != Value::Kind::kString || (*module)->kind != Value::Kind::kString) {
          return Fail("STACK_GLOBAL needs two strings");
        }
        return Global((*module)->s, (*name)->s);
      }
      case 'R': return Reduce();
      case 'b': {  // BUILD: only the state dict's _metadata on an OrderedDict, ignored.
        auto state = Pop();
        if (!state.ok()) return state.status();
        if (stack_.empty()) return Fail("BUILD with an empty stack");
        if (stack_.back()->kind != Value::Kind::kDict) {
          return Fail(absl::StrCat("BUILD on a ", KindName(stack_.back()->kind),
                                   " (only an OrderedDict's metadata is accepted)"));
        }
        return absl::OkStatus();
      }
      case 's': {
        auto v = Pop();
        if (!v.ok()) return v.status();
        auto k = Pop();
        if (!k.ok()) return k.status();
        if (stack_.empty()) return Fail("SETITEM with an empty stack");
        return SetItems(stack_.back(), {*k, *v});
      }
      case 'u': {
        auto kv = PopMark();
        if (!kv.ok()) return kv.status();
        if (stack_.empty()) return Fail("SETITEMS with an empty stack");
        return SetItems(stack_.back(), *kv);
      }
      case 'a': {
        auto v = Pop();
        if (!v.ok()) return v.status();
        if (stack_.empty() || stack_.back()->kind != Value::Kind::kList) {
          return Fail("APPEND to a value that is not a list");
        }
        stack_.back()->items.push_back(*v);
        return absl::OkStatus();
      }
      case 'e': {
        auto items = PopMark();
        if (!items.ok()) return items.status();
        if (stack_.empty() || stack_.back()->kind != Value::Kind::kList) {
          return Fail("APPENDS to a value that is not a list");
        }
        for (Value* v : *items) stack_.back()->items.push_back(v);
        return absl::OkStatus();
      }
      case 'Q': return PersistentLoad();
      case '.':
        stopped_ = true;
        return absl::OkStatus();
      default: {
        const char* name = OpcodeName(op);
        char hex[8];
        std::snprintf(hex, sizeof(hex), "0x%02x", op);
        return Fail(absl::StrCat("unsupported pickle opcode ", name ? name : "(unknown)", " (",
                                 hex, ")"));
      }
    }
  }

  static constexpr size_t kMaxStack = 1 << 20;
  static constexpr size_t kMaxMemo = 1 << 24;

  const uint8_t* d_;
  size_t n_;
  std::string where_;
  size_t pos_ = 0;
  size_t op_pos_ = 0;
  bool stopped_ = false;
  std::deque<Value> arena_;  // stable addresses
  std::vector<Value*> stack_;
  std::vector<size_t> marks_;
  // TRAP: a map, not a vector indexed by the memo key. With a vector, one LONG_BINPUT of
  // index 2^24 - 1 (a 7-byte pickle) allocated and zeroed 128 MiB (1.6 s under ASan; found by
  // fuzz/pickle_fuzzer as its slowest inputs). The map holds only the keys that were put, and
  // MEMOIZE's key is the number of entries, as in Python's unpickler (len(self.memo)).
  std::unordered_map<uint64_t, Value*> memo_;
};

bool AllTensors(const Value* dict) {
  if (dict->kind != Value::Kind::kDict || dict->dict.empty()) return false;
  for (const auto& kv : dict->dict) {
    if (kv.first->kind != Value::Kind::kString || kv.second->kind != Value::Kind::kTensor) {
      return false;
    }
  }
  return true;
}

}  // namespace

absl::StatusOr<StateDict> ReadTorchZipCheckpoint(std::shared_ptr<const MappedFile> file) {
  auto archive = ZipArchive::Open(file);
  if (!archive.ok()) return archive.status();
  const std::string& path = file->path();
  // torch.save names the top folder after the file; find "<prefix>/data.pkl".
  std::string prefix;
  for (const auto& [name, entry] : archive->entries()) {
    if (absl::EndsWith(name, "/data.pkl") &&
        name.find('/') == name.size() - std::strlen("/data.pkl")) {
      prefix = name.substr(0, name.size() - std::strlen("data.pkl"));
      break;
    }
  }
  if (prefix.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": zip archive without <name>/data.pkl: not a torch.save checkpoint"));
  }
  auto pickle = archive->Read(prefix + "data.pkl");
  if (!pickle.ok()) return pickle.status();
  RestrictedUnpickler unpickler(*pickle, path);
  auto root = unpickler.Run();
  if (!root.ok()) return root.status();

  StateDict out;
  out.format = WeightsFormat::kTorchZip;
  out.file = file;
  const Value* model = nullptr;
  if ((*root)->kind != Value::Kind::kDict) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": the pickled object is a ", KindName((*root)->kind), ", not a dict"));
  }
  if (AllTensors(*root)) {
    model = *root;  // a bare state dict
  } else {
    for (const auto& [k, v] : (*root)->dict) {
      if (k->kind != Value::Kind::kString) continue;
      if ((k->s == "model" || k->s == "state_dict") && v->kind == Value::Kind::kDict) model = v;
      if (k->s == "global_step" && v->kind == Value::Kind::kInt) out.global_step = v->i;
    }
  }
  if (model == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": no state dict inside: expected a dict of tensors or a dict with a \"model\" "
              "entry"));
  }
  for (const auto& [k, v] : model->dict) {
    if (k->kind != Value::Kind::kString || v->kind != Value::Kind::kTensor) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": state dict entry ", k->kind == Value::Kind::kString ? k->s : "(non-string)",
          " is a ", KindName(v->kind), ", not a tensor"));
    }
    const Value* storage = v->storage;
    std::string record = absl::StrCat(prefix, "data/", storage->storage_key);
    auto bytes = archive->Read(record);
    if (!bytes.ok()) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": tensor ", k->s, ": storage ",
                                                     record, " is missing from the archive"));
    }
    TensorRecord t = v->tensor;
    t.storage = reinterpret_cast<const uint8_t*>(bytes->data());
    t.storage_bytes = bytes->size();
    uint64_t need = static_cast<uint64_t>(storage->storage_numel) * DTypeSize(t.dtype);
    if (bytes->size() < need) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": tensor ", k->s, ": storage ",
                                                     record, " holds ", bytes->size(),
                                                     " bytes, the pickle claims ", need));
    }
    out.tensors.emplace_back(k->s, std::move(t));
  }
  return out;
}

}  // namespace sm4depth
