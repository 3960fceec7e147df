"""dan.demos: small runnable examples that show a mechanism of the paper in seconds (SPEC §8).
Built on dan.training only; the CLI (``danctl demo``) prints and draws what they return."""
