// Checks for the CLI's flags (numbers, and the files they name), with messages a user can act
// on.
//
// Trap: CLI11 2.1's own PositiveNumber and NonNegativeNumber are double ranges whose message
// prints the bounds with std::to_string ("--stride: Value 0 not in range 0.000000 to
// 179769313486231570814527423731704356798070567525844996598917476803157...000000"), and they
// say the same for a value that is not a number at all ("--max-frames abc"). CLI::Range says
// "not in range" for "abc" too. These say what the flag takes and what it got:
//   --stride: must be a whole number >= 1, got '0'
//   --window: must be a whole number in 1..256, got 'abc'
//   --connect-timeout: must be a number > 0, got '-3'
// Every numeric flag of `sm4depth` uses one of them (cli_test checks a few of each kind).
#pragma once

#include <CLI/CLI.hpp>

#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <filesystem>
#include <limits>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/ascii.h"
#include "absl/strings/str_format.h"

namespace sm4depth::cli {

// The longest wait a flag in seconds asks for that is kept as given (a year); beyond it the
// deadline (now + wait) would overflow the clock and lie in the past.
inline constexpr double kLongestWaitS = 365.0 * 24 * 3600;

namespace flag_checks_internal {

inline bool ParseWhole(const std::string& s, int64_t* v) {
  const char* end = s.data() + s.size();
  auto r = std::from_chars(s.data(), end, *v);
  return r.ec == std::errc() && r.ptr == end && !s.empty();
}

// Digits, after an optional '-': a whole number written in decimal, of any size.
inline bool IsDecimal(const std::string& s) {
  const size_t digits = !s.empty() && s[0] == '-' ? 1 : 0;
  return s.size() > digits && s.find_first_not_of("0123456789", digits) == std::string::npos;
}

inline bool ParseNumber(const std::string& s, double* v) {
  if (s.empty()) return false;
  char* end = nullptr;
  *v = std::strtod(s.c_str(), &end);
  return end == s.c_str() + s.size() && std::isfinite(*v);
}

// "must be WANT, got 'TEXT'" where ok(TEXT) is false; `desc` is what --help shows.
template <typename Ok>
CLI::Validator Checked(const std::string& want, const std::string& desc, Ok ok) {
  return CLI::Validator(
      [want, ok](std::string& s) -> std::string {
        return ok(s) ? std::string() : absl::StrFormat("must be %s, got '%s'", want, s);
      },
      desc);
}

}  // namespace flag_checks_internal

// A whole number in [min, max]; max defaults to "no upper bound".
inline CLI::Validator WholeNumber(int64_t min,
                                  int64_t max = std::numeric_limits<int64_t>::max()) {
  const bool bounded = max != std::numeric_limits<int64_t>::max();
  return flag_checks_internal::Checked(
      bounded ? absl::StrFormat("a whole number in %d..%d", min, max)
              : absl::StrFormat("a whole number >= %d", min),
      bounded ? absl::StrFormat("%d..%d", min, max) : absl::StrFormat(">=%d", min),
      [min, max](const std::string& s) {
        int64_t v = 0;
        return flag_checks_internal::ParseWhole(s, &v) && v >= min && v <= max;
      });
}

// A whole number for which ok(v) holds, said as `want`: "a multiple of 16", "an odd whole
// number >= 1".
template <typename Ok>
CLI::Validator WholeNumberThat(const std::string& want, const std::string& desc, Ok ok) {
  return flag_checks_internal::Checked(want, desc, [ok](const std::string& s) {
    int64_t v = 0;
    return flag_checks_internal::ParseWhole(s, &v) && ok(v);
  });
}

// A finite number above `above` (exclusive): durations, rates, distances.
inline CLI::Validator NumberAbove(double above) {
  return flag_checks_internal::Checked(
      absl::StrFormat("a number > %g", above), absl::StrFormat(">%g", above),
      [above](const std::string& s) {
        double v = 0;
        return flag_checks_internal::ParseNumber(s, &v) && v > above;
      });
}

// A finite number in [min, max].
inline CLI::Validator NumberIn(double min, double max) {
  return flag_checks_internal::Checked(
      absl::StrFormat("a number in [%g, %g]", min, max), absl::StrFormat("[%g, %g]", min, max),
      [min, max](const std::string& s) {
        double v = 0;
        return flag_checks_internal::ParseNumber(s, &v) && v >= min && v <= max;
      });
}

// Whole numbers are read in decimal only, in every integer flag of `app` and its subcommands
// (and so in the server's --config file, whose values go through the same flags).
// TRAP: CLI11 2.1 converts an integer with strtoll(s, nullptr, 0): "--max-batch-size 010" was 8
// (octal) while the range checks above (from_chars) read 10, "0x10" was 16, and a number past
// 64 bits was clamped to INT64_MAX without a word. The transform below runs before any other
// check and the conversion: leading zeros go ("010" -> "10", "-007" -> "-7"); a flag with no
// check of its own (the server's) also refuses anything but a decimal whole number in 64 bits.
inline void DecimalIntegers(CLI::App& app) {
  for (CLI::Option* option : app.get_options()) {
    const std::string type = option->get_type_name();
    if (type.rfind("INT", 0) != 0 && type.rfind("UINT", 0) != 0) continue;
    bool checked = true;
    try {
      option->get_validator(0);
    } catch (const CLI::OptionNotFound&) {
      checked = false;
    }
    option->transform(CLI::Validator(
        [checked](std::string& s) -> std::string {
          const size_t digits = !s.empty() && s[0] == '-' ? 1 : 0;
          const size_t first = s.find_first_not_of('0', digits);
          if (first != digits && first != std::string::npos && absl::ascii_isdigit(s[first])) {
            s.erase(digits, first - digits);
          } else if (first == std::string::npos && s.size() > digits) {
            s = "0";
          }
          int64_t v = 0;
          if (checked || flag_checks_internal::ParseWhole(s, &v)) return std::string();
          return flag_checks_internal::IsDecimal(s)
                     ? absl::StrFormat("%s is out of range", s)
                     : absl::StrFormat("must be a whole number, got '%s'", s);
        },
        ""));
  }
  for (CLI::App* sub : app.get_subcommands([](CLI::App*) { return true; })) {
    DecimalIntegers(*sub);
  }
}

// A file to write, where "-" stands for standard output (as for `bench --json -`): it was a
// file named "-" in the working directory.
inline CLI::Validator DashIsStdout() {
  return CLI::Validator(
      [](std::string& s) -> std::string {
        if (s == "-") s = "/dev/stdout";
        return std::string();
      },
      "");
}

// A path that must not be empty: an unset variable in a script (--out "$OUT") made the outputs
// land in / (depth/000000.exr under the root).
inline CLI::Validator NotEmpty() {
  return CLI::Validator(
      [](std::string& s) -> std::string {
        return s.empty() ? std::string("must not be empty (an unset variable?)") : std::string();
      },
      "");
}

// CLI11's own parse errors, said plainly where it has a poor sentence for them (the rest are
// kept as they are):
//   "--fx: At Most 1 required but received 2"      -> "--fx is given 2 times; give it once"
//   "Could not convert: --max-batch-size = abc"    -> "--max-batch-size: must be a whole
//                                                      number, got 'abc'"
// `app` is the parsed program: an option is looked up in it and its subcommands for its type.
inline std::string FlagErrorMessage(const CLI::App& app, const CLI::ParseError& e) {
  const std::string what = e.what();
  const std::string at_most = ": At Most 1 required but received ";
  if (const size_t at = what.find(at_most); at != std::string::npos) {
    return absl::StrFormat("%s is given %s times; give it once", what.substr(0, at),
                           what.substr(at + at_most.size()));
  }
  const std::string convert = "Could not convert: ";
  if (const size_t eq = what.find(" = "); what.rfind(convert, 0) == 0 && eq != std::string::npos) {
    const std::string name = what.substr(convert.size(), eq - convert.size());
    const std::string value = what.substr(eq + 3);
    const CLI::Option* option = nullptr;
    std::vector<const CLI::App*> apps = {&app};
    for (size_t i = 0; i < apps.size() && option == nullptr; ++i) {
      option = apps[i]->get_option_no_throw(name);
      for (const CLI::App* sub : apps[i]->get_subcommands()) apps.push_back(sub);
    }
    // The option's type name, without its checks' descriptions ("INT:>=1").
    std::string type = option != nullptr ? option->get_type_name() : "";
    type = type.substr(0, type.find(':'));
    const bool whole = type == "INT" || type == "UINT";
    // A decimal whole number that did not convert is past the flag's type (an int).
    if (whole && flag_checks_internal::IsDecimal(value)) {
      return absl::StrFormat("%s: %s is out of range", name, value);
    }
    const std::string want = whole               ? "a whole number"
                             : type == "FLOAT"   ? "a number"
                             : type == "BOOLEAN" ? "true or false"
                                                 : "";
    if (!want.empty()) return absl::StrFormat("%s: must be %s, got '%s'", name, want, value);
    return absl::StrFormat("%s: cannot take '%s'", name, value);
  }
  return what;
}

// A file a flag names: an output to write or an input the command reads.
struct FileFlag {
  std::string flag;  // "--frames-csv", or what the input is: "the input video", "--calib"
  std::string path;
};

// Streams (URLs, "-") and paths under /dev/ or /proc/ are not files that could be lost.
inline bool CountedFile(const std::string& p) {
  return !p.empty() && p != "-" && p.find("://") == std::string::npos &&
         p.rfind("/dev/", 0) != 0 && p.rfind("/proc/", 0) != 0;
}

// The same file is the same path once made absolute and normal (links followed where they
// exist) or the same inode.
inline bool SameFile(const std::string& a, const std::string& b) {
  namespace fs = std::filesystem;
  std::error_code ea, eb;
  if (fs::exists(a, ea) && fs::exists(b, eb)) return fs::equivalent(a, b, ea) && !ea;
  const fs::path ca = fs::weakly_canonical(fs::absolute(a, ea), ea);
  const fs::path cb = fs::weakly_canonical(fs::absolute(b, eb), eb);
  return !ea && !eb && ca == cb;
}

// Every output its own file, and none of them an input. Trap: `--frames-csv clip.avi` wrote the
// CSV over the video it had just read, `--mask depth.pfm --out depth.pfm` kept only the mask,
// and two streaming outputs on one path ran the whole video before failing at the end.
inline absl::Status DistinctFiles(const std::vector<FileFlag>& outputs,
                                  const std::vector<FileFlag>& inputs) {
  for (size_t i = 0; i < outputs.size(); ++i) {
    const FileFlag& out = outputs[i];
    if (!CountedFile(out.path)) continue;
    for (const FileFlag& in : inputs) {
      if (CountedFile(in.path) && SameFile(out.path, in.path)) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "%s %s is %s: writing it would destroy the input", out.flag, out.path, in.flag));
      }
    }
    for (size_t j = 0; j < i; ++j) {
      if (CountedFile(outputs[j].path) && SameFile(out.path, outputs[j].path)) {
        return absl::InvalidArgumentError(
            absl::StrFormat("%s %s is also %s; give each output a file of its own", out.flag,
                            out.path, outputs[j].flag));
      }
    }
  }
  return absl::OkStatus();
}

// None of `files` directly in one of `dirs`, the directories a run fills with files it names
// itself (DIR/depth/000000.exr, ...). Trap: `--frames-csv out/depth/000000.exr` was written
// over that frame's depth, and the summary counted the depth as written and the CSV as not.
inline absl::Status OutsideDirectories(const std::vector<FileFlag>& files,
                                       const std::vector<FileFlag>& dirs) {
  namespace fs = std::filesystem;
  for (const FileFlag& file : files) {
    if (!CountedFile(file.path)) continue;
    std::string parent = fs::path(file.path).parent_path().string();
    if (parent.empty()) parent = ".";
    for (const FileFlag& dir : dirs) {
      if (!dir.path.empty() && SameFile(parent, dir.path)) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "%s %s is in %s, where this run writes %s: give it a place outside it", file.flag,
            file.path, dir.path, dir.flag));
      }
    }
  }
  return absl::OkStatus();
}

}  // namespace sm4depth::cli
