name: retry_bad_default
args:
  attempts: {default: 0, description: "a default the parameter refuses"}
root:
  retry:
    attempts: "{attempts}"
    child: {fail: {reason: "never works"}}
