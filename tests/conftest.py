import os

# generated assets (the low-poly Panda) go to a per-run cache unless the caller chose one
os.environ.setdefault("SUGAR_CACHE", os.path.join(os.path.dirname(__file__), "..", ".cache", "sugar_envs"))
