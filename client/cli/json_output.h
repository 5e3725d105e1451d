// The CLI's --json documents (infer, info, bench): nlohmann::ordered_json, so the keys come out
// in the order each command sets them.
#ifndef SM4DEPTH_CLIENT_CLI_JSON_OUTPUT_H_
#define SM4DEPTH_CLIENT_CLI_JSON_OUTPUT_H_

#include <charconv>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace sm4depth::cli {

using Json = nlohmann::ordered_json;

// Two spaces per level and a final newline. Bytes that are not UTF-8 (a file name on Linux can
// be any bytes) are written as U+FFFD: with nlohmann's default (strict) dump() throws
// type_error 316 instead. NaN and infinity are written as null (JSON has neither).
inline std::string DumpJson(const Json& j) {
  return j.dump(2, ' ', false, Json::error_handler_t::replace) + "\n";
}

// A float as the shortest decimal that reads back as the same float. A float widened to double
// keeps its binary value, and nlohmann prints every double in full: 0.3f would come out as
// 0.30000001192092896. (from_chars, not strtod: strtod reads the locale's decimal point.)
inline double FloatForJson(float f) {
  char buf[32];
  const char* end = std::to_chars(buf, buf + sizeof(buf), f).ptr;
  double d = f;
  std::from_chars(buf, end, d);
  return d;
}

inline Json FloatsForJson(const std::vector<float>& v) {
  Json a = Json::array();
  for (float x : v) a.push_back(FloatForJson(x));
  return a;
}

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_JSON_OUTPUT_H_
