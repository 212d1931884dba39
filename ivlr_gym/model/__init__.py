"""The IVLR model: image codec, tokenizer, transformer backbone, flow-matching and action heads."""
