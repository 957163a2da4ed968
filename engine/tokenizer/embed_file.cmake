# Writes a C++ source holding the bytes of a file:
#   cmake -DINPUT=<file> -DOUTPUT=<file.cc> -DNAMESPACE=<ns> -DSYMBOL=<array> -DSIZE_SYMBOL=<size>
#         -P embed_file.cmake
# defines `const unsigned char <ns>::<array>[]` and `const std::size_t <ns>::<size>`. Run at build
# time (add_custom_command with INPUT in DEPENDS), so editing INPUT regenerates and rebuilds.
foreach(var INPUT OUTPUT NAMESPACE SYMBOL SIZE_SYMBOL)
  if(NOT DEFINED ${var})
    message(FATAL_ERROR "embed_file.cmake: -D${var}=... is required")
  endif()
endforeach()

file(READ "${INPUT}" hex HEX)
string(LENGTH "${hex}" hex_len)
if(hex_len EQUAL 0)
  message(FATAL_ERROR "embed_file.cmake: ${INPUT} is empty")
endif()
# "0xab," per byte, 16 bytes per line (CMake regexes have no {n}, so the pattern is spelled out).
string(REGEX REPLACE "([0-9a-f][0-9a-f])" "0x\\1," bytes "${hex}")
string(REPEAT "0x[0-9a-f][0-9a-f]," 16 line_pattern)
string(REGEX REPLACE "(${line_pattern})" "\\1\n" bytes "${bytes}")
get_filename_component(input_name "${INPUT}" NAME)

set(content "// Generated from ${input_name} by engine/tokenizer/embed_file.cmake; do not edit.
#include <cstddef>

namespace ${NAMESPACE} {

extern const unsigned char ${SYMBOL}[];
extern const std::size_t ${SIZE_SYMBOL};

alignas(16) const unsigned char ${SYMBOL}[] = {
${bytes}
};
const std::size_t ${SIZE_SYMBOL} = sizeof(${SYMBOL});

}  // namespace ${NAMESPACE}
")
# Leave the output untouched when nothing changed, so dependents do not rebuild.
set(write TRUE)
if(EXISTS "${OUTPUT}")
  file(READ "${OUTPUT}" old)
  if(old STREQUAL content)
    set(write FALSE)
  endif()
endif()
if(write)
  file(WRITE "${OUTPUT}" "${content}")
endif()
