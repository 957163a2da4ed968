#include "tools/cli_flags.h"

#include <algorithm>
#include <cmath>
#include <cstdio>

#include "absl/flags/commandlineflag.h"
#include "absl/flags/reflection.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"

namespace blurr {
namespace {

void PrintHelp(absl::string_view program, absl::string_view usage, absl::string_view filter) {
  std::fprintf(stdout, "%s\n\nFlags:\n", std::string(usage).c_str());
  std::vector<absl::CommandLineFlag*> flags;
  for (const auto& [name, flag] : absl::GetAllFlags()) {
    if (!filter.empty() && !absl::StrContains(flag->Filename(), filter)) continue;
    flags.push_back(flag);
  }
  std::sort(flags.begin(), flags.end(),
            [](const absl::CommandLineFlag* a, const absl::CommandLineFlag* b) { return a->Name() < b->Name(); });
  for (const absl::CommandLineFlag* f : flags) {
    std::fprintf(stdout, "  --%s  %s (default: %s)\n", std::string(f->Name()).c_str(), f->Help().c_str(),
                 f->DefaultValue().c_str());
  }
  (void)program;
}

}  // namespace

int ParseFlagsOrExitCode(int argc, char** argv, absl::string_view program, absl::string_view usage,
                         absl::string_view flag_file_filter) {
  const std::string prog(program);
  for (int i = 1; i < argc; ++i) {
    absl::string_view arg = argv[i];
    if (arg == "--help" || arg == "-h" || arg == "--helpfull") {
      PrintHelp(program, usage, flag_file_filter);
      return 0;
    }
    if (!absl::ConsumePrefix(&arg, "--") && !absl::ConsumePrefix(&arg, "-")) {
      std::fprintf(stderr, "%s: unexpected argument '%s' (flags look like --name=value; see --help)\n",
                   prog.c_str(), argv[i]);
      return 2;
    }
    absl::string_view name = arg;
    absl::string_view value;
    bool has_value = false;
    if (const size_t eq = arg.find('='); eq != absl::string_view::npos) {
      name = arg.substr(0, eq);
      value = arg.substr(eq + 1);
      has_value = true;
    }
    absl::CommandLineFlag* flag = absl::FindCommandLineFlag(name);
    std::string bool_value;
    if (flag == nullptr && !has_value && absl::StartsWith(name, "no")) {
      absl::CommandLineFlag* negated = absl::FindCommandLineFlag(name.substr(2));
      if (negated != nullptr && negated->IsOfType<bool>()) {
        flag = negated;
        bool_value = "false";
        value = bool_value;
        has_value = true;
      }
    }
    if (flag == nullptr || flag->IsRetired()) {
      std::fprintf(stderr, "%s: unknown flag --%s (see --help)\n", prog.c_str(), std::string(name).c_str());
      return 2;
    }
    if (!has_value) {
      if (flag->IsOfType<bool>()) {
        value = "true";
      } else if (i + 1 < argc) {
        value = argv[++i];
      } else {
        std::fprintf(stderr, "%s: flag --%s needs a value\n", prog.c_str(), std::string(name).c_str());
        return 2;
      }
    }
    std::string error;
    if (!flag->ParseFrom(value, &error)) {
      std::fprintf(stderr, "%s: bad value '%s' for --%s: %s\n", prog.c_str(), std::string(value).c_str(),
                   std::string(name).c_str(), error.c_str());
      return 2;
    }
  }
  return -1;
}

bool ParseFloatList(absl::string_view text, std::vector<float>* out) {
  out->clear();
  if (absl::StripAsciiWhitespace(text).empty()) return true;
  for (absl::string_view item : absl::StrSplit(text, ',')) {
    float v = 0;
    if (!absl::SimpleAtof(absl::StripAsciiWhitespace(item), &v) || !std::isfinite(v)) return false;
    out->push_back(v);
  }
  return true;
}

}  // namespace blurr
