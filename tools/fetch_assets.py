"""Fetch the third-party data files (MakeHuman data from the anny wheel, MediaPipe model)."""
from mitsuface.assets import fetch_all

if __name__ == "__main__":
    for k, v in fetch_all().items():
        print(f"{k}: {v}")
