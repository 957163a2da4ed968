#include "server/validation.h"

#include <cmath>

#include "absl/strings/ascii.h"
#include "absl/strings/escaping.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace blurr {
namespace {

std::string CameraList(const ObservationSpec& spec) { return absl::StrJoin(spec.cameras, ", "); }

// The first non-finite value, or -1.
int FirstNonFinite(const google::protobuf::RepeatedField<float>& values) {
  for (int i = 0; i < values.size(); ++i) {
    if (!std::isfinite(values.Get(i))) return i;
  }
  return -1;
}

}  // namespace

absl::Status ValidateInstruction(absl::string_view instruction) {
  if (absl::StripAsciiWhitespace(instruction).empty()) {
    return absl::InvalidArgumentError(
        "instruction is empty; send the task in words, e.g. \"put the spoon on the towel\"");
  }
  if (instruction.size() > kInstructionMaxBytes) {
    return absl::InvalidArgumentError(absl::StrCat("instruction has ", instruction.size(), " bytes; send at most ",
                                                   kInstructionMaxBytes, " bytes of UTF-8"));
  }
  return absl::OkStatus();
}

absl::Status ValidateObservation(const v1::Observation& observation, const ObservationSpec& spec) {
  if (observation.images().empty()) {
    return absl::InvalidArgumentError(absl::StrCat("observation has no images; send at least one camera image (",
                                                   CameraList(spec), ")"));
  }
  std::vector<bool> seen(spec.cameras.size(), false);
  for (int i = 0; i < observation.images_size(); ++i) {
    const v1::Image& image = observation.images(i);
    const std::string where = absl::StrCat("observation.images[", i, "]");
    if (image.camera().empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat(where, ".camera is empty; set it to one of ", CameraList(spec)));
    }
    int slot = -1;
    for (size_t c = 0; c < spec.cameras.size(); ++c) {
      if (spec.cameras[c] == image.camera()) slot = static_cast<int>(c);
    }
    if (slot < 0) {
      return absl::InvalidArgumentError(absl::StrCat(where, ".camera '", absl::CEscape(image.camera()),
                                                     "' is not a camera of this model; use one of ",
                                                     CameraList(spec)));
    }
    if (seen[slot]) {
      return absl::InvalidArgumentError(
          absl::StrCat(where, ": camera '", image.camera(), "' appears twice; send each camera at most once"));
    }
    seen[slot] = true;
    const std::string cam = absl::StrCat(where, " (camera '", image.camera(), "')");
    if (image.encoding() != v1::IMAGE_ENCODING_RAW_RGB8) {
      return absl::InvalidArgumentError(
          absl::StrCat(cam, ": encoding ", v1::ImageEncoding_Name(image.encoding()).empty()
                                               ? absl::StrCat(static_cast<int>(image.encoding()))
                                               : v1::ImageEncoding_Name(image.encoding()),
                       " is not supported; send IMAGE_ENCODING_RAW_RGB8 (height x width x 3 bytes, row-major)"));
    }
    if (image.width() < 1 || image.width() > kImageMaxSide || image.height() < 1 || image.height() > kImageMaxSide) {
      return absl::InvalidArgumentError(absl::StrCat(cam, ": size ", image.width(), "x", image.height(),
                                                     " is out of range; width and height must be 1..",
                                                     kImageMaxSide, " pixels"));
    }
    const size_t expected = static_cast<size_t>(image.width()) * image.height() * 3;
    if (image.data().size() != expected) {
      return absl::InvalidArgumentError(absl::StrCat(cam, ": data has ", image.data().size(), " bytes, but width ",
                                                     image.width(), " x height ", image.height(), " x 3 = ", expected,
                                                     "; send exactly height x width x 3 bytes of RGB, no padding"));
    }
  }
  if (observation.state_size() != spec.state_dim) {
    return absl::InvalidArgumentError(absl::StrCat("observation.state has ", observation.state_size(),
                                                   " values; this model expects ", spec.state_dim,
                                                   " (StartEpisodeResponse.state_dim)"));
  }
  if (int i = FirstNonFinite(observation.state()); i >= 0) {
    return absl::InvalidArgumentError(absl::StrCat("observation.state[", i, "] is ", observation.state(i),
                                                   "; every state value must be a finite number"));
  }
  if (!observation.noise().empty()) {
    if (observation.noise_size() != spec.noise_values) {
      return absl::InvalidArgumentError(absl::StrCat(
          "observation.noise has ", observation.noise_size(), " values; send none (the episode's seeded noise) or ",
          spec.noise_values, " (horizon x model_action_dim)"));
    }
    if (int i = FirstNonFinite(observation.noise()); i >= 0) {
      return absl::InvalidArgumentError(absl::StrCat("observation.noise[", i, "] is ", observation.noise(i),
                                                     "; every noise value must be a finite number"));
    }
  }
  return absl::OkStatus();
}

Observation ToEngineObservation(const v1::Observation& observation) {
  Observation out;
  out.images.reserve(observation.images_size());
  for (const v1::Image& image : observation.images()) {
    out.images.push_back(NamedImage{image.camera(), image.width(), image.height(),
                                    reinterpret_cast<const uint8_t*>(image.data().data())});
  }
  out.state.assign(observation.state().begin(), observation.state().end());
  if (!observation.noise().empty()) out.noise.emplace(observation.noise().begin(), observation.noise().end());
  return out;
}

}  // namespace blurr
