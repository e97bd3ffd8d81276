"""Agents for BallBeam-v0: classical controllers and learned policies behind one protocol."""

from agents.base import Agent, AgentContext, ClassicalAgent, register_agent
from agents.learned import load
from agents.presets import available, make

__all__ = ["Agent", "AgentContext", "ClassicalAgent", "available", "make", "register_agent", "load"]
