# Tests of engine/tokenizer: the bundled SentencePiece model and the pi0 prompt format.
blurr_add_test(tokenizer_test
  SOURCES tokenizer_test.cc
  LIBS blurr_tokenizer blurr_core)
