#include "engine/tokenizer/tokenizer.h"

#include <algorithm>
#include <cstdint>
#include <fstream>
#include <iterator>
#include <memory>
#include <string>
#include <vector>

#include "engine/core/random.h"
#include "engine/tokenizer/bundled_model.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;

constexpr int kPi0MaxLen = 48;
const char kModelPath[] = BLURR_SOURCE_DIR "/engine/tokenizer/data/blurr_robot_spm.model";

std::unique_ptr<Tokenizer> LoadBundled() {
  auto tokenizer = Tokenizer::FromBundledModel();
  EXPECT_TRUE(tokenizer.ok()) << tokenizer.status();
  return tokenizer.ok() ? std::move(tokenizer).value() : nullptr;
}

std::vector<int32_t> EncodeOrDie(const Tokenizer& tokenizer, const std::string& text) {
  auto ids = tokenizer.Encode(text);
  EXPECT_TRUE(ids.ok()) << ids.status();
  return ids.ok() ? *ids : std::vector<int32_t>{};
}

std::vector<std::string> Pieces(const Tokenizer& tokenizer, const std::vector<int32_t>& ids) {
  std::vector<std::string> pieces;
  for (int32_t id : ids) {
    auto piece = tokenizer.IdToPiece(id);
    pieces.push_back(piece.ok() ? *piece : "<error>");
  }
  return pieces;
}

// Random text over an alphabet with ASCII letters, digits, punctuation, spaces, tabs and
// multi-byte UTF-8 (2, 3 and 4 bytes), so byte-fallback paths are exercised.
std::string RandomText(Rng& rng, int num_chars) {
  static const char* const kAlphabet[] = {
      "a", "e", "o", "t", "s", "p", "u", "n", "Q", "Z", "0", "7", "9", " ", " ", "  ", "\t",
      ",", ".", "!", "?", "\"", "'", "(", ")", "-", ":", ";", "/", "_", "é", "ß", "ü", "€",
      "中", "ロ", "🤖", "👍", "the ", "spoon ", "towel", "drawer"};
  constexpr int kAlphabetSize = sizeof(kAlphabet) / sizeof(kAlphabet[0]);
  std::string out;
  for (int i = 0; i < num_chars; ++i) out += kAlphabet[rng.NextU64() % kAlphabetSize];
  return out;
}

TEST(BundledModelTest, LoadsWithTheDeclaredVocabSize) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  EXPECT_EQ(BundledTokenizerVocabSize(), 1024);
  EXPECT_EQ(tokenizer->vocab_size(), BundledTokenizerVocabSize());
}

TEST(BundledModelTest, EmbeddedBytesEqualTheCheckedInModelFile) {
  std::ifstream in(kModelPath, std::ios::binary);
  ASSERT_TRUE(in) << kModelPath;
  const std::string file_bytes((std::istreambuf_iterator<char>(in)),
                               std::istreambuf_iterator<char>());
  ASSERT_FALSE(file_bytes.empty());
  EXPECT_TRUE(BundledTokenizerModel() == file_bytes)
      << "embedded " << BundledTokenizerModel().size() << " bytes, file " << file_bytes.size();
}

TEST(TokenizerTest, SpecialIdsMatchPaliGemma) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  EXPECT_EQ(tokenizer->pad_id(), 0);
  EXPECT_EQ(tokenizer->eos_id(), 1);
  EXPECT_EQ(tokenizer->bos_id(), 2);
  EXPECT_EQ(tokenizer->unk_id(), 3);
  EXPECT_EQ(*tokenizer->IdToPiece(0), "<pad>");
  EXPECT_EQ(*tokenizer->IdToPiece(1), "</s>");
  EXPECT_EQ(*tokenizer->IdToPiece(2), "<s>");
  EXPECT_EQ(*tokenizer->IdToPiece(3), "<unk>");
}

TEST(TokenizerTest, NewlineIsOneTokenOfItsOwn) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  const std::vector<int32_t> ids = EncodeOrDie(*tokenizer, "\n");
  ASSERT_EQ(ids.size(), 1u);
  EXPECT_EQ(*tokenizer->IdToPiece(ids[0]), "\n");  // not the byte piece <0x0A>, not <unk>
  EXPECT_NE(ids[0], tokenizer->unk_id());
  // Inside text the newline stays that same single piece.
  const std::vector<int32_t> mixed = EncodeOrDie(*tokenizer, "open\nclose");
  EXPECT_EQ(std::count(mixed.begin(), mixed.end(), ids[0]), 1);
}

TEST(TokenizerTest, EncodesWordsWithoutDummyPrefix) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  // Like Gemma's model: no "▁" before the first word, "▁" before each following word.
  EXPECT_THAT(Pieces(*tokenizer, EncodeOrDie(*tokenizer, "put the spoon on the towel")),
              ElementsAre("put", "▁the", "▁spoon", "▁on", "▁the", "▁towel"));
  // Digits are split one per piece.
  EXPECT_THAT(Pieces(*tokenizer, EncodeOrDie(*tokenizer, "42")), ElementsAre("4", "2"));
}

TEST(TokenizerTest, FromFileMatchesBundledModel) {
  auto from_file = Tokenizer::FromFile(kModelPath);
  ASSERT_TRUE(from_file.ok()) << from_file.status();
  auto bundled = LoadBundled();
  ASSERT_NE(bundled, nullptr);
  Rng rng(11);
  for (int i = 0; i < 20; ++i) {
    const std::string text = RandomText(rng, 30);
    EXPECT_EQ(EncodeOrDie(**from_file, text), EncodeOrDie(*bundled, text)) << text;
  }
}

TEST(TokenizerTest, LoadErrors) {
  auto missing = Tokenizer::FromFile("/nonexistent/blurr/tokenizer.model");
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  auto empty = Tokenizer::FromSerializedModel("");
  EXPECT_EQ(empty.status().code(), absl::StatusCode::kInvalidArgument);
  auto garbage = Tokenizer::FromSerializedModel("this is not a protobuf \xff\xfe\x01");
  EXPECT_EQ(garbage.status().code(), absl::StatusCode::kInvalidArgument);
  // A truncated model must be rejected too, not crash.
  const absl::string_view bytes = BundledTokenizerModel();
  auto truncated = Tokenizer::FromSerializedModel(bytes.substr(0, bytes.size() / 2 + 3));
  EXPECT_FALSE(truncated.ok());
}

TEST(TokenizerTest, DecodeInvertsEncodeOnRandomText) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  Rng rng(1234);
  for (int i = 0; i < 200; ++i) {
    const std::string text = RandomText(rng, 1 + static_cast<int>(rng.NextU64() % 40));
    const std::vector<int32_t> ids = EncodeOrDie(*tokenizer, text);
    for (int32_t id : ids) {
      ASSERT_GE(id, 0);
      ASSERT_LT(id, tokenizer->vocab_size());
      ASSERT_NE(id, tokenizer->unk_id()) << "byte fallback should cover every character";
    }
    auto decoded = tokenizer->Decode(ids);
    ASSERT_TRUE(decoded.ok()) << decoded.status();
    EXPECT_EQ(*decoded, text);
  }
}

TEST(TokenizerTest, DecodeSkipsControlPiecesAndRejectsBadIds) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  std::vector<int32_t> ids = EncodeOrDie(*tokenizer, "fold the towel");
  ids.insert(ids.begin(), tokenizer->bos_id());
  ids.push_back(tokenizer->eos_id());
  ids.push_back(tokenizer->pad_id());
  EXPECT_EQ(*tokenizer->Decode(ids), "fold the towel");
  EXPECT_EQ(tokenizer->Decode({5, -1}).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(tokenizer->Decode({tokenizer->vocab_size()}).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(tokenizer->IdToPiece(1 << 20).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(TokenizerTest, EncodeRejectsInvalidUtf8AndNul) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  for (const std::string& bad :
       {std::string("put\xff"), std::string("\xc3"), std::string("\xc0\xaf"),
        std::string("a\xed\xa0\x80"), std::string("\xf4\x90\x80\x80"), std::string("a\0b", 3)}) {
    EXPECT_EQ(tokenizer->Encode(bad).status().code(), absl::StatusCode::kInvalidArgument);
  }
}

TEST(CleanPi0PromptTest, StripsThenReplacesUnderscoresAndNewlines) {
  EXPECT_EQ(CleanPi0Prompt("\t put_the_spoon\non the towel \n"), "put the spoon on the towel");
  // strip() runs before the replacements: underscores at the ends survive as spaces.
  EXPECT_EQ(CleanPi0Prompt("_open the drawer_"), " open the drawer ");
  EXPECT_EQ(CleanPi0Prompt("open\n\nclose"), "open  close");
  // Only "\n" is replaced inside; other whitespace stays.
  EXPECT_EQ(CleanPi0Prompt("a\tb\rc"), "a\tb\rc");
  // Python's strip() also removes Unicode whitespace (U+3000, U+00A0, U+2003) and \x1c..\x1f.
  EXPECT_EQ(CleanPi0Prompt("\xe3\x80\x80pick up the cup\xc2\xa0\xe2\x80\x83\x1f"),
            "pick up the cup");
  // No lower-casing, non-space Unicode kept.
  EXPECT_EQ(CleanPi0Prompt(" Put the CRÈME brûlée "), "Put the CRÈME brûlée");
  EXPECT_EQ(CleanPi0Prompt(" \n\t "), "");
  EXPECT_EQ(CleanPi0Prompt(""), "");
}

TEST(TokenizePi0PromptTest, LayoutIsBosTextNewlineThenPadding) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  const std::string text = "put the spoon on the towel";
  const std::vector<int32_t> text_ids = EncodeOrDie(*tokenizer, text);
  const std::vector<int32_t> newline_ids = EncodeOrDie(*tokenizer, "\n");
  ASSERT_EQ(newline_ids.size(), 1u);

  auto prompt = TokenizePi0Prompt(*tokenizer, text, kPi0MaxLen);
  ASSERT_TRUE(prompt.ok()) << prompt.status();
  ASSERT_EQ(prompt->ids.size(), static_cast<size_t>(kPi0MaxLen));
  ASSERT_EQ(prompt->mask.size(), static_cast<size_t>(kPi0MaxLen));
  const int n = static_cast<int>(text_ids.size()) + 2;
  EXPECT_EQ(prompt->num_valid, n);
  EXPECT_FALSE(prompt->truncated);
  EXPECT_EQ(prompt->ids[0], 2);  // BOS
  for (size_t i = 0; i < text_ids.size(); ++i) EXPECT_EQ(prompt->ids[1 + i], text_ids[i]) << i;
  EXPECT_EQ(prompt->ids[n - 1], newline_ids[0]);
  for (int i = 0; i < kPi0MaxLen; ++i) {
    EXPECT_EQ(prompt->mask[i], i < n ? 1 : 0) << i;
    if (i >= n) {
      EXPECT_EQ(prompt->ids[i], 0) << i;
    }
  }
  // No EOS anywhere.
  EXPECT_EQ(std::count(prompt->ids.begin(), prompt->ids.end(), tokenizer->eos_id()), 0);
}

TEST(TokenizePi0PromptTest, NewlineIsTokenizedSeparatelyFromText) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  // A trailing space in the cleaned text (from a trailing "_") must stay a piece of the text,
  // and the newline piece follows it: [BOS] + encode("open ") + encode("\n").
  const std::vector<int32_t> text_ids = EncodeOrDie(*tokenizer, "open ");
  const std::vector<int32_t> newline_ids = EncodeOrDie(*tokenizer, "\n");
  auto prompt = TokenizePi0Prompt(*tokenizer, "open_", kPi0MaxLen);
  ASSERT_TRUE(prompt.ok()) << prompt.status();
  std::vector<int32_t> expected = {tokenizer->bos_id()};
  expected.insert(expected.end(), text_ids.begin(), text_ids.end());
  expected.insert(expected.end(), newline_ids.begin(), newline_ids.end());
  EXPECT_EQ(std::vector<int32_t>(prompt->ids.begin(), prompt->ids.begin() + prompt->num_valid),
            expected);
}

TEST(TokenizePi0PromptTest, CleaningMakesVariantsIdentical) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  auto plain = TokenizePi0Prompt(*tokenizer, "put the spoon on the towel", kPi0MaxLen);
  auto messy = TokenizePi0Prompt(*tokenizer, "  put_the spoon\non_the_towel\n\n", kPi0MaxLen);
  ASSERT_TRUE(plain.ok() && messy.ok());
  EXPECT_EQ(plain->ids, messy->ids);
  EXPECT_EQ(plain->mask, messy->mask);
  // Case is kept: a capitalised prompt tokenizes differently.
  auto upper = TokenizePi0Prompt(*tokenizer, "Put the spoon on the towel", kPi0MaxLen);
  ASSERT_TRUE(upper.ok());
  EXPECT_NE(plain->ids, upper->ids);
}

TEST(TokenizePi0PromptTest, ExactFitIsNotTruncated) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  const std::string text = "open the top drawer and put the bowl inside";
  const int n = static_cast<int>(EncodeOrDie(*tokenizer, text).size()) + 2;
  auto prompt = TokenizePi0Prompt(*tokenizer, text, n);
  ASSERT_TRUE(prompt.ok()) << prompt.status();
  EXPECT_FALSE(prompt->truncated);
  EXPECT_EQ(prompt->num_valid, n);
  EXPECT_EQ(prompt->ids.size(), static_cast<size_t>(n));
  EXPECT_EQ(std::count(prompt->mask.begin(), prompt->mask.end(), 1), n);
  EXPECT_EQ(prompt->ids.back(), EncodeOrDie(*tokenizer, "\n")[0]);
}

TEST(TokenizePi0PromptTest, LongPromptIsTruncatedWithFullMask) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  std::string text;
  for (int i = 0; i < 12; ++i) {
    text += "put both the alphabet soup and the tomato sauce in the basket ";
  }
  auto full = TokenizePi0Prompt(*tokenizer, text, 4096);
  ASSERT_TRUE(full.ok());
  ASSERT_FALSE(full->truncated);
  ASSERT_GT(full->num_valid, kPi0MaxLen);

  auto prompt = TokenizePi0Prompt(*tokenizer, text, kPi0MaxLen);
  ASSERT_TRUE(prompt.ok()) << prompt.status();
  EXPECT_TRUE(prompt->truncated);
  EXPECT_EQ(prompt->num_valid, kPi0MaxLen);
  ASSERT_EQ(prompt->ids.size(), static_cast<size_t>(kPi0MaxLen));
  EXPECT_EQ(std::vector<int32_t>(full->ids.begin(), full->ids.begin() + kPi0MaxLen), prompt->ids);
  EXPECT_EQ(std::vector<uint8_t>(kPi0MaxLen, 1), prompt->mask);
  // One token too many is enough to truncate.
  auto by_one = TokenizePi0Prompt(*tokenizer, "fold the towel", 3);
  ASSERT_TRUE(by_one.ok());
  EXPECT_TRUE(by_one->truncated);
  EXPECT_EQ(by_one->ids[0], tokenizer->bos_id());
}

TEST(TokenizePi0PromptTest, EmptyOrWhitespacePromptIsRejected) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  for (const char* prompt : {"", " ", "\n", " \t\n\r ", "\xe3\x80\x80"}) {
    auto result = TokenizePi0Prompt(*tokenizer, prompt, kPi0MaxLen);
    ASSERT_FALSE(result.ok()) << '"' << prompt << '"';
    EXPECT_EQ(result.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(result.status().message()), HasSubstr("instruction is empty"));
  }
}

TEST(TokenizePi0PromptTest, InvalidUtf8AndNulAreRejected) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  for (const std::string& bad :
       {std::string("put the \xff spoon"), std::string("cup\xe2\x82"), std::string("\xc1\x81"),
        std::string("put\0the spoon", 13), std::string(" \0", 2)}) {
    auto result = TokenizePi0Prompt(*tokenizer, bad, kPi0MaxLen);
    ASSERT_FALSE(result.ok());
    EXPECT_EQ(result.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(result.status().message()), HasSubstr("instruction"));
  }
}

TEST(TokenizePi0PromptTest, BadMaxLenIsRejected) {
  auto tokenizer = LoadBundled();
  ASSERT_NE(tokenizer, nullptr);
  for (int max_len : {0, -1, kPi0PromptMaxLenLimit + 1}) {
    EXPECT_EQ(TokenizePi0Prompt(*tokenizer, "fold the towel", max_len).status().code(),
              absl::StatusCode::kInvalidArgument)
        << max_len;
  }
}

TEST(TokenizePi0PromptTest, DeterministicAcrossCallsAndInstances) {
  auto first = LoadBundled();
  auto second = LoadBundled();
  ASSERT_NE(first, nullptr);
  ASSERT_NE(second, nullptr);
  Rng rng(99);
  for (int i = 0; i < 50; ++i) {
    const std::string text = "x" + RandomText(rng, 1 + static_cast<int>(rng.NextU64() % 60));
    auto a = TokenizePi0Prompt(*first, text, kPi0MaxLen);
    auto b = TokenizePi0Prompt(*first, text, kPi0MaxLen);
    auto c = TokenizePi0Prompt(*second, text, kPi0MaxLen);
    ASSERT_TRUE(a.ok() && b.ok() && c.ok()) << text;
    EXPECT_EQ(a->ids, b->ids);
    EXPECT_EQ(a->ids, c->ids);
    EXPECT_EQ(a->mask, c->mask);
    EXPECT_EQ(a->num_valid, c->num_valid);
    EXPECT_EQ(a->truncated, c->truncated);
    EXPECT_EQ(a->num_valid, std::count(a->mask.begin(), a->mask.end(), 1));
  }
}

}  // namespace
}  // namespace blurr
