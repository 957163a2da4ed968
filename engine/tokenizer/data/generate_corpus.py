#!/usr/bin/env python3
"""Writes robot_instructions.txt, the corpus BLURR's own SentencePiece model is trained on.

The lines are robot-manipulation instructions in the styles of Bridge / SimplerEnv, LIBERO, ALOHA
and DROID, built from templates (verbs x objects x places x adjectives), plus numbers and
punctuation so that digits, commas and quotes get pieces of their own. The output is fully
determined by SEED: rerunning the script reproduces the committed file byte for byte.

Usage: generate_corpus.py [OUTPUT]   (default: robot_instructions.txt next to this script)
"""

import os
import random
import sys

SEED = 20240611
NUM_LINES = 6000

COLORS = ["red", "blue", "green", "yellow", "black", "white", "orange", "purple", "pink",
          "brown", "gray", "silver", "wooden", "metal", "plastic", "glass"]
SIZES = ["small", "large", "big", "tiny", "tall", "short", "long", "round", "square", "flat"]
ORDINALS = ["left", "right", "front", "back", "top", "bottom", "middle", "leftmost",
            "rightmost", "nearest", "farthest", "first", "second", "third", "last"]

OBJECTS = [
    "spoon", "fork", "knife", "spatula", "towel", "cloth", "sponge", "cup", "mug", "bowl",
    "plate", "pot", "pan", "lid", "kettle", "bottle", "can", "carrot", "eggplant", "banana",
    "apple", "orange", "lemon", "corn", "potato", "tomato", "mushroom", "strawberry", "grapes",
    "block", "cube", "ball", "marker", "pen", "pencil", "book", "box", "basket", "bag",
    "shirt", "sock", "shoe", "toy car", "stuffed animal", "rubber duck", "cereal box",
    "ketchup bottle", "milk carton", "soup can", "tomato sauce", "butter", "cream cheese",
    "alphabet soup", "salad dressing", "bbq sauce", "chocolate pudding", "orange juice",
    "wine bottle", "cookie box", "coke can", "pepsi can", "7up can", "sprite can",
    "screwdriver", "hammer", "wrench", "tape", "scissors", "battery", "remote control",
    "phone", "charger", "cable", "headphones", "keyboard", "mouse", "lamp", "candle",
    "tissue box", "paper towel", "napkin", "chopsticks", "ladle", "whisk", "cutting board",
    "dish rack", "tray", "jar", "honey jar", "salt shaker", "pepper shaker", "bread", "cheese",
    "egg", "drawer handle", "peg", "ring", "cylinder", "triangle", "star", "coin",
]

PLACES = [
    "table", "counter", "sink", "stove", "stovetop", "burner", "shelf", "cabinet", "drawer",
    "microwave", "oven", "fridge", "dishwasher", "basket", "bin", "tray", "plate", "bowl",
    "towel", "cloth", "cutting board", "dish rack", "box", "bucket", "pan", "pot", "chair",
    "floor", "desk", "wooden box", "caddy", "rack", "coaster", "mat", "table edge",
]

PREPOSITIONS = ["on", "onto", "in", "into", "inside", "on top of", "next to", "beside",
                "behind", "in front of", "to the left of", "to the right of", "near", "under",
                "above", "between the cup and"]

PICK_VERBS = ["pick up", "grab", "grasp", "lift", "take", "get", "hold", "raise"]
PLACE_VERBS = ["put", "place", "move", "set", "drop", "stack", "push", "slide", "transfer",
               "bring", "carry", "relocate"]
ARTICULATED = [
    ("open", "drawer"), ("close", "drawer"), ("open", "cabinet door"), ("close", "cabinet door"),
    ("open", "microwave"), ("close", "microwave"), ("open", "oven door"), ("close", "oven door"),
    ("open", "fridge"), ("close", "fridge"), ("open", "lid"), ("close", "lid"),
    ("turn on", "stove"), ("turn off", "stove"), ("turn on", "faucet"), ("turn off", "faucet"),
    ("turn on", "lamp"), ("turn off", "lamp"), ("flip", "switch"), ("press", "button"),
    ("pull", "handle"), ("rotate", "knob"), ("twist", "cap"), ("unscrew", "bottle cap"),
]
DEFORMABLE = ["fold the towel", "fold the cloth", "fold the shirt", "unfold the towel",
              "flatten the cloth", "wipe the table", "wipe the counter with the sponge",
              "sweep the crumbs into the dustpan", "hang the towel on the rack",
              "roll the towel", "spread the cloth on the table", "fold the napkin in half"]
ALOHA = ["transfer the cube to the other arm", "insert the peg into the socket",
         "hand over the marker", "put the battery into the remote",
         "thread the cable through the ring", "tie the shoelace", "uncap the pen",
         "put the lid on the pot", "open the ziploc bag", "put the candy in the bag",
         "tear off a piece of tape", "slot the battery", "hang the mug on the hook",
         "screw the cap onto the bottle", "pour the beads into the cup",
         "put on the shoe", "zip the bag", "fold the t-shirt"]
DIRECTIONS = ["left", "right", "forward", "backward", "up", "down", "clockwise",
              "counterclockwise", "towards the camera", "away from the robot"]
UNITS = ["cm", "centimeters", "mm", "inches", "degrees", "seconds", "times"]
ADVERBS = ["carefully", "slowly", "quickly", "gently", "firmly"]
POLITE = ["please ", "Please ", "", "", "", "", "Now ", "Robot, ", "Then ", "Next, "]
ENDINGS = ["", "", "", "", ".", ".", "!", " please", ", then stop.", " and then return home."]


def choice(rng, items):
    return items[rng.randrange(len(items))]


def noun_phrase(rng):
    obj = choice(rng, OBJECTS)
    r = rng.random()
    if r < 0.35:
        return "the " + obj
    if r < 0.55:
        return "the " + choice(rng, COLORS) + " " + obj
    if r < 0.70:
        return "the " + choice(rng, SIZES) + " " + obj
    if r < 0.80:
        return "the " + choice(rng, ORDINALS) + " " + obj
    if r < 0.88:
        return "a " + obj
    if r < 0.94:
        return "the " + choice(rng, SIZES) + " " + choice(rng, COLORS) + " " + obj
    return str(rng.randint(2, 5)) + " " + obj + ("es" if obj.endswith(("h", "x", "s")) else "s")


def place_phrase(rng):
    place = choice(rng, PLACES)
    r = rng.random()
    if r < 0.6:
        return "the " + place
    if r < 0.8:
        return "the " + choice(rng, COLORS) + " " + place
    return "the " + choice(rng, ORDINALS) + " " + place


def sentence(rng):
    kind = rng.random()
    if kind < 0.30:  # Bridge / SimplerEnv: "put the spoon on the towel"
        s = "%s %s %s %s" % (choice(rng, PLACE_VERBS), noun_phrase(rng),
                             choice(rng, PREPOSITIONS), place_phrase(rng))
    elif kind < 0.42:
        s = "%s %s" % (choice(rng, PICK_VERBS), noun_phrase(rng))
        if rng.random() < 0.4:
            s += " from " + place_phrase(rng)
    elif kind < 0.55:  # articulated objects: "open the top drawer"
        verb, thing = choice(rng, ARTICULATED)
        mod = choice(rng, ORDINALS + ["", "", ""])
        s = "%s the %s%s" % (verb, (mod + " ") if mod else "", thing)
    elif kind < 0.65:  # LIBERO long-horizon: "put both X and Y in the basket"
        s = "put both %s and %s %s %s" % (noun_phrase(rng), noun_phrase(rng),
                                         choice(rng, ["in", "into", "on"]), place_phrase(rng))
        if rng.random() < 0.3:
            s = "%s and %s" % (s, sentence_simple(rng))
    elif kind < 0.72:
        s = choice(rng, DEFORMABLE)
    elif kind < 0.80:
        s = choice(rng, ALOHA)
    elif kind < 0.88:  # numbers
        s = "move the gripper %s %d %s" % (choice(rng, DIRECTIONS), rng.randint(1, 90),
                                           choice(rng, UNITS))
        if rng.random() < 0.3:
            s += ", then %s" % sentence_simple(rng)
    elif kind < 0.94:  # DROID-style free-form
        s = "%s %s %s and %s" % (choice(rng, ADVERBS), choice(rng, PLACE_VERBS),
                                 noun_phrase(rng), sentence_simple(rng))
    else:  # quoted, punctuated, list-like
        a, b = noun_phrase(rng), noun_phrase(rng)
        s = choice(rng, [
            'pick "%s" and then "%s"' % (a, b),
            "step 1: grab %s; step 2: put it %s %s" % (a, choice(rng, PREPOSITIONS),
                                                      place_phrase(rng)),
            "stack %s on %s (carefully)" % (a, b),
            "sort the objects: %s, %s, and %s" % (a, b, noun_phrase(rng)),
            "what should the robot do with %s?" % a,
            "put_%s_in_%s" % (a.split()[-1], place_phrase(rng).split()[-1]),
            "task %d/%d: %s" % (rng.randint(1, 9), rng.randint(10, 50), sentence_simple(rng)),
        ])
    s = choice(rng, POLITE) + s + choice(rng, ENDINGS)
    r = rng.random()
    if r < 0.12:
        s = s[0].upper() + s[1:]
    elif r < 0.15:
        s = s.upper()
    return s


def sentence_simple(rng):
    return "%s %s %s %s" % (choice(rng, PLACE_VERBS), noun_phrase(rng),
                            choice(rng, PREPOSITIONS), place_phrase(rng))


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    out_path = sys.argv[1] if len(sys.argv) > 1 else os.path.join(here, "robot_instructions.txt")
    rng = random.Random(SEED)
    seen = set()
    lines = []
    # The exact task strings of well-known benchmarks come first.
    for fixed in ["put the spoon on the towel", "put carrot on plate", "stack the green block on the yellow block",
                  "put eggplant into yellow basket", "open the top drawer", "close the middle drawer",
                  "pick coke can", "move near", "fold the towel",
                  "put both the alphabet soup and the tomato sauce in the basket",
                  "turn on the stove and put the moka pot on it",
                  "open the top drawer and put the bowl inside",
                  "put the black bowl on the plate", "put the cream cheese in the bowl",
                  "transfer the cube", "insert the peg into the socket"]:
        seen.add(fixed)
        lines.append(fixed)
    while len(lines) < NUM_LINES:
        s = sentence(rng)
        if s not in seen:
            seen.add(s)
            lines.append(s)
    with open(out_path, "w", encoding="utf-8", newline="\n") as f:
        for line in lines:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
