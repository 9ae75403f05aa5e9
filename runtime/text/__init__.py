"""Text: the prompt layout and tokenizer, the text encoder, and speculative encoding of interim transcripts."""
