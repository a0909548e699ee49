"""The held-out split: whole ApolloScape training sequences kept out of training.

Neighbouring windows of one file overlap in up to 11 of 12 frames, so validation holds out
whole files, never windows. Every 7th file in name order (8 of 53), fixed so that every
predictor and benchmark is selected and scored on the same sequences.
"""

from __future__ import annotations

VALIDATION_FILES = (
    "result_9048_1_frame.txt",
    "result_9051_5_frame.txt",
    "result_9053_11_frame.txt",
    "result_9054_5_frame.txt",
    "result_9055_8_frame.txt",
    "result_9058_6_frame.txt",
    "result_9061_1_frame.txt",
    "result_9063_3_frame.txt",
)
