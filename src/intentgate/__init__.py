"""intentgate: an intent-gating decision layer between an AV planner and maneuver commitment."""

__version__ = "0.1.0"
