class Shutdown:
    def __init__(self, *, reason="shutdown"):
        self.reason = reason
