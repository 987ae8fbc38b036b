"""Evaluation: NaviTrace-compatible scoring, benchmark tables, closed-loop SR/SPL/STT, figures."""
