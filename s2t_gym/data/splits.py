"""The held-out split: whole ApolloScape training sequences kept out of training.

Neighbouring windows of one file overlap in up to 11 of 12 frames, so validation holds out
whole files, never windows. Every 7th file in name order (8 of 53), fixed so that every
predictor and benchmark is selected and scored on the same sequences.
"""

from __future__ import annotations

VALIDATION_FILES = (
    "result_9048_1_frame.txt",
    "result_9050_4_frame.txt",
    "result_9052_5_frame.txt",
    "result_9054_2_frame.txt",
    "result_9055_4_frame.txt",
    "result_9057_5_frame.txt",
    "result_9059_8_frame.txt",
    "result_9061_8_frame.txt",
)
