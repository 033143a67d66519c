"""Fine-tune a model's encoder (VAE, then memory LSTM) on logged flights with the policy frozen (paper §V: the reality gap).

The paper crossed the sim-to-real gap by fine-tuning the VAE and the LSTM on real depth and keeping the
policy. `run_finetune` does that over MCAP flight logs:

1. Read every log through `flightlog.reader.FlightLogReader` (tolerant of truncated/damaged files): the policy
   ticks (/x_t, stamped with the exposure time of the frame the daemon used) give the timeline. A tick's
   image is its raw /depth frame run through `depth.preprocess_depth` with the MODEL's preprocessing spec
   (the function and parameters the daemon feeds the encoder with); where /depth's rate limit left that
   frame out, the daemon's own logged network input (/depth/input) at that stamp; failing both, the nearest
   raw frame within `align_tol_s`. Where a raw frame and the logged input exist for the same tick they are
   compared and a difference is reported. A new sequence (LSTM state reset) starts at the first tick and
   after a pause in the ticks longer than `gap_s` (the daemon resets the memory whenever it enters the
   avoid phase).
2. Split by flight: the last ceil(held_out_fraction x n) logs (at least one) are held out.
3. Stage 1: the VAE from the model's weights, paper Eq. 1 (beta, horizontal flips, Adam) on the training
   flights' images; early stopping on the held-out images' Eq. 1 loss (the parent's own loss is the
   first "best", so a fine-tune that does not help keeps the parent's weights).
4. Stage 2: the LSTM and its reconstruction head from the model's weights, with the new encoder (and its
   decoder) frozen, on whole flight sequences, the model's own T and reconstruction terms (paper Eq. 2);
   early stopping on the held-out flights.
5. Table II (mean +- std over held-out images of the per-image mean absolute error, grey levels 0-255) of
   the past/current/future reconstructions, parent vs fine-tuned, and a reconstruction figure (paper
   Fig. 2b: original vs reconstructed past and current image).
6. Export through `learning.export.export_model` (ONNX, parity on held-out logged sequences, manifest with
   the parent model, MODEL_CARD.md, torch/), then the fine-tuning record (log sha256s, before/after errors)
   is added to the manifest's `extra.finetune` and the model card, and the folder re-hashed.

The policy's weights are copied byte for byte. Every stage checkpoints (train_state.pt) and resumes.

Files: `config`, `logs` (reading flight logs into sequences), `model_folder`, `packing`, `table2` (the
evaluation), `stages` (the VAE and LSTM loops), `report` (figure, Table II text), `run` (`run_finetune`).
"""
