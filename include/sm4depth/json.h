// A small JSON value type with a strict parser and a writer.
//
// Used for the safetensors header (untrusted input: depth- and size-limited), the CLI's --json
// metadata and the fixture's manifest. Numbers are kept as double plus, when they are integral
// and fit, an exact int64 (tensor offsets in safetensors headers exceed 2^53 only in theory).
#ifndef SM4DEPTH_JSON_H_
#define SM4DEPTH_JSON_H_

#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace sm4depth {

class JsonValue {
 public:
  enum class Type { kNull, kBool, kNumber, kString, kArray, kObject };
  using Array = std::vector<JsonValue>;
  // Insertion-ordered object: writers keep the order the caller chose.
  using Object = std::vector<std::pair<std::string, JsonValue>>;

  JsonValue() = default;
  JsonValue(std::nullptr_t) {}
  JsonValue(bool b) : type_(Type::kBool), bool_(b) {}
  JsonValue(int v) : JsonValue(static_cast<int64_t>(v)) {}
  JsonValue(int64_t v)
      : type_(Type::kNumber), number_(static_cast<double>(v)), int_(v), is_int_(true) {}
  JsonValue(uint64_t v) : JsonValue(static_cast<int64_t>(v)) {}
  JsonValue(double v) : type_(Type::kNumber), number_(v) {}
  JsonValue(const char* s) : type_(Type::kString), string_(s) {}
  JsonValue(std::string s) : type_(Type::kString), string_(std::move(s)) {}
  JsonValue(Array a) : type_(Type::kArray), array_(std::move(a)) {}
  JsonValue(Object o) : type_(Type::kObject), object_(std::move(o)) {}
  template <typename T>
  static JsonValue FromVector(const std::vector<T>& v) {
    Array a;
    a.reserve(v.size());
    for (const T& x : v) a.emplace_back(x);
    return JsonValue(std::move(a));
  }

  Type type() const { return type_; }
  bool is_null() const { return type_ == Type::kNull; }
  bool is_bool() const { return type_ == Type::kBool; }
  bool is_number() const { return type_ == Type::kNumber; }
  bool is_int() const { return type_ == Type::kNumber && is_int_; }
  bool is_string() const { return type_ == Type::kString; }
  bool is_array() const { return type_ == Type::kArray; }
  bool is_object() const { return type_ == Type::kObject; }

  bool as_bool() const { return bool_; }
  double as_double() const { return number_; }
  int64_t as_int() const { return is_int_ ? int_ : static_cast<int64_t>(number_); }
  const std::string& as_string() const { return string_; }
  const Array& as_array() const { return array_; }
  const Object& as_object() const { return object_; }
  Object& mutable_object() { return object_; }
  Array& mutable_array() { return array_; }

  // Object lookup; nullptr when absent or when this is not an object.
  const JsonValue* Find(absl::string_view key) const;
  // Appends (or replaces) a member; turns a null value into an object.
  JsonValue& Set(std::string key, JsonValue value);

  // Compact when indent < 0, else pretty-printed with that many spaces per level.
  std::string Dump(int indent = -1) const;

 private:
  void DumpTo(std::string* out, int indent, int level) const;

  Type type_ = Type::kNull;
  bool bool_ = false;
  double number_ = 0;
  int64_t int_ = 0;
  bool is_int_ = false;
  std::string string_;
  Array array_;
  Object object_;
};

struct JsonParseLimits {
  int max_depth = 64;
  size_t max_bytes = 256u << 20;
};

// Parses exactly one JSON value (surrounding white space allowed). Errors name the byte offset.
absl::StatusOr<JsonValue> ParseJson(absl::string_view text, JsonParseLimits limits = {});

}  // namespace sm4depth

#endif  // SM4DEPTH_JSON_H_
