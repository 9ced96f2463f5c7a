class DeclareLaunchArgument:
    def __init__(self, name, *, default_value=None, description=""):
        self.name, self.default_value, self.description = name, default_value, description


class EmitEvent:
    def __init__(self, *, event):
        self.event = event


class RegisterEventHandler:
    def __init__(self, event_handler):
        self.event_handler = event_handler
