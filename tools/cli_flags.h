// Command-line parsing for BLURR's tools and server over Abseil flags, with one difference from
// absl::ParseCommandLine: any bad argument (unknown flag, unparsable value, stray positional)
// prints a message naming the flag and returns exit code 2, as every BLURR tool promises.
//
//   int main(int argc, char** argv) {
//     if (int rc = blurr::ParseFlagsOrExitCode(argc, argv, "blurr-act", kUsage); rc >= 0) return rc;
//     ...
//   }
#pragma once

#include <string>
#include <vector>

#include "absl/strings/string_view.h"

namespace blurr {

// Returns -1 when the flags parsed and the program should go on; otherwise the exit code to return
// (0 after --help, 2 after an error, already reported on stderr). `usage` heads --help; only
// flags defined in files whose path contains `flag_file_filter` are listed there.
int ParseFlagsOrExitCode(int argc, char** argv, absl::string_view program, absl::string_view usage,
                         absl::string_view flag_file_filter = "");

// Splits "a,b,c" into floats; false if any item is not a finite number.
bool ParseFloatList(absl::string_view text, std::vector<float>* out);

}  // namespace blurr
