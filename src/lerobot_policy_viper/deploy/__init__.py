"""Deployment: LeRobot's asynchronous policy server serving Viper (`policy_server`, needs
`lerobot[async]`), and hardware-free LeRobot robots (`robots`: the simulated ALOHA tasks and a
mock arm with cameras of any sizes) for `lerobot-record` and the async robot client."""

from .robots import ViperAlohaSim, ViperAlohaSimConfig, ViperMock, ViperMockConfig

__all__ = ["ViperAlohaSim", "ViperAlohaSimConfig", "ViperMock", "ViperMockConfig"]
