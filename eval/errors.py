"""The error both evaluators raise (eval.metaworld.evaluate, eval.habitat.evaluate,
eval.prompt_use.evaluate): a setting, checkpoint, dataset or prompt encoder that cannot be
evaluated, named in one line. A ValueError, as the errors it stands for."""


class EvalError(ValueError):
    pass
