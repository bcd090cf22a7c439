"""cot-gym agents: fast flow-matching chunk policies with conditional OT couplings."""

from agents.cot_agent import CotAgent

__all__ = ["CotAgent"]
