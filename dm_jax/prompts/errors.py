"""The error every prompt encoder raises: a bad setting, missing weights or features, a
mismatch with a checkpoint's record. A ValueError, so CLIs report it in one line."""


class PromptEncoderError(ValueError):
    pass
