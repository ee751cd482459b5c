"""The contract every part of pew-nav agrees on, and the rules shared by training and the
runtime."""
