/* Batched two-player Hanabi steps over HLE's C API: the C backend of envs.hanabi.HanabiVecEnv.
 *
 * One call handles all N games of an env, so Python pays a few calls per step instead of
 * ~10 cffi calls per game. The kernels do what the pure-Python backend does, in the same order
 * (tests/test_hanabi_env.py runs the two side by side and each against HLE itself):
 *
 *   hb_reset    a new HLE state in every slot, chance cards dealt;
 *   hb_apply    apply N true-frame moves, deal chance cards, end/score/bombed, and start a new
 *               game in every slot whose game ended (auto-reset);
 *   hb_observe  both seats' canonical encodings straight into the [N, 2, D] output, renamed
 *               by each seat's Other-Play permutation, last action hidden if asked; legal
 *               masks and aux labels from the same data.
 *
 * Python draws the Other-Play permutations between hb_apply and hb_observe (numpy, with the
 * env's generator), which keeps the random streams identical to the Python backend.
 *
 * The encoding. HLE's own encoder (EncodeObservation) builds a HanabiObservation and a
 * "0,1,..." string per seat: ~80 % of a step's time. Here the canonical encoding
 * (envs/hanabi_layout.py describes it) is written from the state instead: hands, board and
 * discard pile through pyhanabi's state functions, and the two parts the C API shows only
 * through observations are kept per game: the last move (the kernel applied it) and each
 * card's hint knowledge, updated the way HLE's HanabiHand::CardKnowledge is (a colour / rank
 * hint sets that value on the matching cards and rules it out on the others; a played or
 * discarded card's knowledge leaves the hand, the replacement is appended knowing nothing).
 *
 * HLE functions are called through pointers that hb_bind receives from pyhanabi's own cffi
 * lib: the extension uses the very libpyhanabi.so that pyhanabi loaded (no link-time path
 * into site-packages), while the compiler checks every call against the declarations of
 * HLE's shipped pyhanabi.h, which the build script (envs/_hanabi_c_build.py) puts ahead of
 * this file together with <stdbool.h>, <stdint.h>, <stdlib.h> and <string.h>.
 */

/* Every HLE function the kernels call; hb_function_names() lists them in this order. */
#define HB_FUNCTIONS(X) \
    X(NewState) X(DeleteState) X(StateApplyMove) X(StateCurPlayer) X(StateDealRandomCard) \
    X(StateEndOfGameStatus) X(StateScore) X(StateGetHandSize) X(StateGetHandCard) \
    X(StateDeckSize) X(StateFireworks) X(StateInformationTokens) X(StateLifeTokens) \
    X(StateDiscardPileSize) X(StateGetDiscard) \
    X(MoveType) X(CardIndex) X(TargetOffset) X(MoveColor) X(MoveRank)

#define HB_DECLARE(name) static __typeof__(&name) hb_##name = NULL;
HB_FUNCTIONS(HB_DECLARE)
#undef HB_DECLARE

#define HB_NAME(name) #name " "
static const char hb_names[] = HB_FUNCTIONS(HB_NAME);
#undef HB_NAME

/* HLE values: CHANCE_PLAYER_ID, EndOfGameType kOutOfLifeTokens, HanabiMove::Type. */
#define HB_CHANCE (-1)
#define HB_OUT_OF_LIFE_TOKENS 1
#define HB_PLAY 1
#define HB_DISCARD 2
#define HB_REVEAL_COLOR 3
#define HB_REVEAL_RANK 4

#define HB_MAX_COLORS 5
#define HB_MAX_RANKS 5
#define HB_MAX_HAND 8

typedef struct hb_dims {
    int num_games;          /* N */
    int num_moves;          /* M: HLE MaxMoves; the no-op is action M */
    int hand_size;          /* H */
    int colors;             /* C */
    int ranks;              /* R */
    int dim;                /* D: bits of one encoding */
    int board;              /* section starts (envs/hanabi_layout.py) */
    int fireworks;
    int info;
    int life;
    int discards;
    int last_action;
    int knowledge;
    int last_action_stop;
    int deck_bits;          /* length of the deck-size thermometer: deck - 2H */
    int max_info;
    int max_life;
    int rank_counts[HB_MAX_RANKS];   /* copies of each rank in one colour */
    int hide_last_action;
    int num_perms;          /* P: Other-Play permutations (C!), row 0 the identity */
} hb_dims;

/* What a player knows of one card in its hand from hints (HLE's CardKnowledge). */
typedef struct hb_knowledge {
    uint8_t colours;        /* bit c: colour c still plausible */
    uint8_t ranks;          /* bit r: rank r still plausible */
    int8_t colour;          /* the hinted colour, -1 if none */
    int8_t rank;            /* the hinted rank, -1 if none */
} hb_knowledge;

/* What the kernels track of one game beside its HLE state. */
typedef struct hb_game {
    hb_knowledge know[2][HB_MAX_HAND];     /* [player, slot] */
    uint8_t discarded[HB_MAX_COLORS * HB_MAX_RANKS];   /* copies in the pile, per card */
    int16_t pile_seen;      /* discard-pile entries already counted */
    /* The last move (type 0: none yet in this game); players absolute. */
    int8_t type, player, target, colour, rank, index;
    int8_t card;            /* played / discarded card, colour * R + rank */
    uint8_t scored, info_token, reveal;
} hb_game;

/* What one HLE move uid is. */
typedef struct hb_move_info {
    int8_t type, index, offset, colour, rank;
} hb_move_info;

typedef struct hb_env {
    hb_dims d;
    pyhanabi_state_t *states;       /* [N] owned here */
    uint8_t *live;                  /* [N] states[g] holds an HLE state */
    hb_game *track;                 /* [N] */
    pyhanabi_game_t *games;         /* [N] the pointers only: Python's HanabiGame owns them */
    pyhanabi_move_t *moves;         /* [M] the pointers only: Python owns them */
    hb_move_info *info;             /* [M] */
    int32_t *running;               /* [N] score of the game in progress */
    int32_t *uids;                  /* [N] scratch: the true-frame move of each game */
    int32_t *uid_table;             /* [2H + C + R] play uids, discard, colour, rank */
    int32_t *obs_src;               /* [P, D] gather index of each permutation */
    int32_t *act_src;               /* [P, A] true-frame action of each seat-frame action */
    uint8_t *bits;                  /* [2, D] scratch: both seats' true-frame encodings */
    uint8_t *legal_true;            /* [2, A] scratch: true-frame legal masks */
} hb_env;

const char *hb_function_names(void) { return hb_names; }

int hb_bind(const uint64_t *addr, int n)
{
    int i = 0;
#define HB_BIND(name) \
    if (i >= n || addr[i] == 0) return -1; \
    hb_##name = (__typeof__(&name))(uintptr_t)addr[i++];
    HB_FUNCTIONS(HB_BIND)
#undef HB_BIND
    return i == n ? 0 : -1;
}

static int hb_bound(void) { return hb_MoveRank != NULL; }

void hb_env_free(hb_env *e)
{
    if (e == NULL)
        return;
    if (e->states != NULL && e->live != NULL)
        for (int g = 0; g < e->d.num_games; g++)
            if (e->live[g])
                hb_DeleteState(&e->states[g]);
    free(e->states); free(e->live); free(e->track); free(e->games); free(e->moves);
    free(e->info); free(e->running); free(e->uids); free(e->uid_table); free(e->obs_src); free(e->act_src);
    free(e->bits); free(e->legal_true);
    free(e);
}

/* Copies every table, so Python's arrays need not outlive the call. NULL on a bad argument,
 * an allocation failure or an unbound API. */
hb_env *hb_env_new(const hb_dims *d, const uint64_t *game_ptrs, const uint64_t *move_ptrs,
                   const int32_t *uid_table, const int32_t *obs_src, const int32_t *act_src)
{
    /* Per-game tables have room for C <= 5 colours, R <= 5 ranks, H <= 8 slots (HLE's limits
     * too: hinted slots live in an 8-bit mask). */
    if (!hb_bound() || d->num_games < 1 || d->num_moves < 1 || d->dim < 1 || d->num_perms < 1
            || d->colors < 1 || d->colors > HB_MAX_COLORS || d->ranks < 1
            || d->ranks > HB_MAX_RANKS || d->hand_size < 1 || d->hand_size > HB_MAX_HAND)
        return NULL;
    hb_env *e = calloc(1, sizeof(hb_env));
    if (e == NULL)
        return NULL;
    e->d = *d;
    size_t N = (size_t)d->num_games, M = (size_t)d->num_moves, A = M + 1, D = (size_t)d->dim;
    size_t P = (size_t)d->num_perms;
    size_t U = 2 * (size_t)d->hand_size + (size_t)d->colors + (size_t)d->ranks;
    e->states = calloc(N, sizeof(pyhanabi_state_t));
    e->live = calloc(N, 1);
    e->track = calloc(N, sizeof(hb_game));
    e->games = malloc(N * sizeof(pyhanabi_game_t));
    e->moves = malloc(M * sizeof(pyhanabi_move_t));
    e->info = malloc(M * sizeof(hb_move_info));
    e->running = calloc(N, sizeof(int32_t));
    e->uids = malloc(N * sizeof(int32_t));
    e->uid_table = malloc(U * sizeof(int32_t));
    e->obs_src = malloc(P * D * sizeof(int32_t));
    e->act_src = malloc(P * A * sizeof(int32_t));
    e->bits = malloc(2 * D);
    e->legal_true = malloc(2 * A);
    if (!e->states || !e->live || !e->track || !e->games || !e->moves || !e->info
            || !e->running || !e->uids || !e->uid_table || !e->obs_src || !e->act_src || !e->bits
            || !e->legal_true) {
        hb_env_free(e);
        return NULL;
    }
    for (size_t g = 0; g < N; g++)
        e->games[g].game = (void *)(uintptr_t)game_ptrs[g];
    for (size_t m = 0; m < M; m++) {
        pyhanabi_move_t *mv = &e->moves[m];
        mv->move = (void *)(uintptr_t)move_ptrs[m];
        hb_move_info *mi = &e->info[m];
        mi->type = (int8_t)hb_MoveType(mv);
        mi->index = (int8_t)hb_CardIndex(mv);
        mi->offset = (int8_t)hb_TargetOffset(mv);
        mi->colour = (int8_t)hb_MoveColor(mv);
        mi->rank = (int8_t)hb_MoveRank(mv);
        int ok = (mi->type == HB_PLAY || mi->type == HB_DISCARD)
                 ? mi->index >= 0 && mi->index < d->hand_size
                 : mi->type == HB_REVEAL_COLOR ? mi->colour >= 0 && mi->colour < d->colors
                 : mi->type == HB_REVEAL_RANK ? mi->rank >= 0 && mi->rank < d->ranks : 0;
        if (!ok) { hb_env_free(e); return NULL; }
    }
    memcpy(e->uid_table, uid_table, U * sizeof(int32_t));
    memcpy(e->obs_src, obs_src, P * D * sizeof(int32_t));
    memcpy(e->act_src, act_src, P * A * sizeof(int32_t));
    for (size_t i = 0; i < P * D; i++)
        if (e->obs_src[i] < 0 || e->obs_src[i] >= (int32_t)D) { hb_env_free(e); return NULL; }
    for (size_t i = 0; i < P * A; i++)
        if (e->act_src[i] < 0 || e->act_src[i] >= (int32_t)A) { hb_env_free(e); return NULL; }
    for (size_t i = 0; i < U; i++)
        if (e->uid_table[i] < 0 || e->uid_table[i] >= (int32_t)M) { hb_env_free(e); return NULL; }
    return e;
}

/* Address of slot g's pyhanabi_state_t, for pyhanabi to copy it (HanabiVecEnv.hle_state). */
uint64_t hb_state_address(hb_env *e, int g) { return (uint64_t)(uintptr_t)&e->states[g]; }

int hb_is_live(hb_env *e, int g) { return e->live[g]; }

static hb_knowledge hb_fresh(const hb_dims *d)
{
    hb_knowledge k = {(uint8_t)((1u << d->colors) - 1), (uint8_t)((1u << d->ranks) - 1), -1, -1};
    return k;
}

/* A new game in slot g, its chance cards dealt (HanabiVecEnv._new_game). */
static void hb_new_game(hb_env *e, int g)
{
    pyhanabi_state_t *st = &e->states[g];
    if (e->live[g])
        hb_DeleteState(st);
    hb_NewState(&e->games[g], st);
    e->live[g] = 1;
    while (hb_StateCurPlayer(st) == HB_CHANCE)
        hb_StateDealRandomCard(st);
    e->running[g] = 0;
    hb_game *t = &e->track[g];
    memset(t, 0, sizeof(*t));
    for (int p = 0; p < 2; p++)
        for (int i = 0; i < HB_MAX_HAND; i++)
            t->know[p][i] = hb_fresh(&e->d);
}

/* acting: [N] the seat to move in each new game. */
void hb_reset(hb_env *e, int8_t *acting)
{
    for (int g = 0; g < e->d.num_games; g++) {
        hb_new_game(e, g);
        acting[g] = (int8_t)hb_StateCurPlayer(&e->states[g]);
    }
}

static int hb_card_index(const hb_dims *d, const pyhanabi_card_t *card)
{
    return card->color * d->ranks + card->rank;
}

/* The tracked part of game g after move m by player p (not a move that ended the game).
 * before_*: the played card's firework and the information tokens before the move. */
static void hb_track(hb_env *e, int g, const hb_move_info *m, int p, int card, int hand_before,
                     int fw_before, int info_before)
{
    const hb_dims *d = &e->d;
    pyhanabi_state_t *st = &e->states[g];
    hb_game *t = &e->track[g];
    t->type = m->type;
    t->player = (int8_t)p;
    t->target = (int8_t)((p + m->offset) % 2);
    t->colour = m->colour;
    t->rank = m->rank;
    t->index = m->index;
    t->scored = t->info_token = t->reveal = 0;
    if (m->type == HB_PLAY || m->type == HB_DISCARD) {
        t->card = (int8_t)card;
        if (m->type == HB_PLAY) {
            t->scored = hb_StateFireworks(st, card / d->ranks) > fw_before;
            t->info_token = hb_StateInformationTokens(st) > info_before;
        }
        /* The card's knowledge leaves the hand; a dealt replacement is appended. */
        hb_knowledge *k = t->know[p];
        for (int i = m->index; i + 1 < hand_before; i++)
            k[i] = k[i + 1];
        if (hb_StateGetHandSize(st, p) == hand_before)
            k[hand_before - 1] = hb_fresh(d);
        int pile = hb_StateDiscardPileSize(st);
        for (; t->pile_seen < pile; t->pile_seen++) {
            pyhanabi_card_t c;
            hb_StateGetDiscard(st, t->pile_seen, &c);
            t->discarded[hb_card_index(d, &c)]++;
        }
    } else {
        const int q = t->target, n = hb_StateGetHandSize(st, q);
        hb_knowledge *k = t->know[q];
        for (int i = 0; i < n; i++) {
            pyhanabi_card_t c;
            hb_StateGetHandCard(st, q, i, &c);
            if (m->type == HB_REVEAL_COLOR) {
                if (c.color == m->colour) {
                    k[i].colour = m->colour;
                    k[i].colours = (uint8_t)(1u << m->colour);
                    t->reveal |= (uint8_t)(1u << i);
                } else {
                    k[i].colours &= (uint8_t)~(1u << m->colour);
                }
            } else {
                if (c.rank == m->rank) {
                    k[i].rank = m->rank;
                    k[i].ranks = (uint8_t)(1u << m->rank);
                    t->reveal |= (uint8_t)(1u << i);
                } else {
                    k[i].ranks &= (uint8_t)~(1u << m->rank);
                }
            }
        }
    }
}

/* actions: [N, 2] each seat's action in its own colour frame; perm_id: [N, 2] each seat's
 * permutation row; legal: [N, 2, A] the masks of the last hb_observe (its legal_keep); acting:
 * [N] in: the seat to move, out: the seat to move next (in the new game where done). The acting
 * seat must give a legal move and the other the no-op (A - 1); else nothing is touched and the
 * result is -(g + 1) for the first such game g. Out, all [N]: reward (score change, minus the
 * fireworks total on losing the last life), done, score (final score where done, else 0),
 * bombed (ended by losing the last life). Returns the number of finished games. */
int hb_apply(hb_env *e, const int64_t *actions, const int64_t *perm_id, const uint8_t *legal,
             float *reward, uint8_t *done, int32_t *score, uint8_t *bombed, int8_t *acting)
{
    const hb_dims *d = &e->d;
    const int N = d->num_games, M = d->num_moves, A = M + 1;
    for (int g = 0; g < N; g++) {
        const int me = acting[g];
        if ((me != 0 && me != 1) || !e->live[g])
            return -(g + 1);
        const size_t row = (size_t)g * 2 + me, other = (size_t)g * 2 + 1 - me;
        const int64_t a = actions[row], p = perm_id[row];
        if (a < 0 || a >= A || actions[other] != M || !legal[row * A + a] || p < 0
                || p >= d->num_perms)
            return -(g + 1);
        e->uids[g] = e->act_src[p * A + a];      /* into the true colour frame */
        if (e->uids[g] >= M)
            return -(g + 1);
    }
    int finished = 0;
    for (int g = 0; g < N; g++) {
        pyhanabi_state_t *st = &e->states[g];
        const int32_t uid = e->uids[g];
        const hb_move_info *m = &e->info[uid];
        const int me = hb_StateCurPlayer(st);
        int card = -1, hand_before = 0, fw_before = 0, info_before = 0;
        if (m->type == HB_PLAY || m->type == HB_DISCARD) {
            pyhanabi_card_t c;
            hb_StateGetHandCard(st, me, m->index, &c);
            card = hb_card_index(d, &c);
            hand_before = hb_StateGetHandSize(st, me);
            fw_before = hb_StateFireworks(st, c.color);
            info_before = hb_StateInformationTokens(st);
        }
        hb_StateApplyMove(st, &e->moves[uid]);
        int p = hb_StateCurPlayer(st);
        while (p == HB_CHANCE) {
            hb_StateDealRandomCard(st);
            p = hb_StateCurPlayer(st);
        }
        int now = hb_StateScore(st);
        int end = hb_StateEndOfGameStatus(st);
        reward[g] = (float)(now - e->running[g]);
        if (end) {
            done[g] = 1;
            score[g] = now;
            bombed[g] = end == HB_OUT_OF_LIFE_TOKENS;
            hb_new_game(e, g);
            p = hb_StateCurPlayer(st);
            finished++;
        } else {
            done[g] = 0;
            score[g] = 0;
            bombed[g] = 0;
            e->running[g] = now;
            hb_track(e, g, m, me, card, hand_before, fw_before, info_before);
        }
        acting[g] = (int8_t)p;
    }
    return finished;
}

/* One game's public facts, read once for both seats' encodings. */
typedef struct hb_view {
    int size[2];                    /* cards in each hand */
    int card[2][HB_MAX_HAND];       /* colour * R + rank of each slot */
    int level[HB_MAX_COLORS];       /* cards played per colour */
    int deck, info, life;
} hb_view;

static void hb_read(hb_env *e, int g, hb_view *v)
{
    const hb_dims *d = &e->d;
    pyhanabi_state_t *st = &e->states[g];
    for (int p = 0; p < 2; p++) {
        v->size[p] = hb_StateGetHandSize(st, p);
        for (int i = 0; i < v->size[p]; i++) {
            pyhanabi_card_t c;
            hb_StateGetHandCard(st, p, i, &c);
            v->card[p][i] = hb_card_index(d, &c);
        }
    }
    for (int c = 0; c < d->colors; c++)
        v->level[c] = hb_StateFireworks(st, c);
    v->deck = hb_StateDeckSize(st);
    v->info = hb_StateInformationTokens(st);
    v->life = hb_StateLifeTokens(st);
}

/* HLE's canonical encoding of game g seen by seat o (true colours) into out [D]. */
static void hb_encode(const hb_env *e, int g, const hb_view *v, int o, uint8_t *out)
{
    const hb_dims *d = &e->d;
    const hb_game *t = &e->track[g];
    const int H = d->hand_size, C = d->colors, R = d->ranks, CR = C * R, q = 1 - o;
    memset(out, 0, (size_t)d->dim);

    /* hands: the partner's cards, then "fewer than H cards" for seat o, then the partner */
    for (int i = 0; i < v->size[q]; i++)
        out[i * CR + v->card[q][i]] = 1;
    out[H * CR] = v->size[o] < H;
    out[H * CR + 1] = v->size[q] < H;

    /* board: deck-size, fireworks one-hot of the top rank, token thermometers */
    memset(out + d->board, 1, (size_t)v->deck);
    for (int c = 0; c < C; c++)
        if (v->level[c] > 0)
            out[d->fireworks + c * R + v->level[c] - 1] = 1;
    memset(out + d->info, 1, (size_t)v->info);
    memset(out + d->life, 1, (size_t)v->life);

    /* discards: per card a thermometer as long as its copies */
    int off = d->discards;
    for (int c = 0; c < C; c++)
        for (int r = 0; r < R; r++) {
            memset(out + off, 1, t->discarded[c * R + r]);
            off += d->rank_counts[r];
        }

    /* last action, players relative to seat o */
    if (t->type != 0) {
        const int la = d->last_action, hint = t->type >= HB_REVEAL_COLOR;
        out[la + (t->player + 2 - o) % 2] = 1;
        out[la + 2 + t->type - HB_PLAY] = 1;
        off = la + 6;
        if (hint)
            out[off + (t->target + 2 - o) % 2] = 1;
        off += 2;
        if (t->type == HB_REVEAL_COLOR)
            out[off + t->colour] = 1;
        off += C;
        if (t->type == HB_REVEAL_RANK)
            out[off + t->rank] = 1;
        off += R;
        if (hint)
            for (int i = 0; i < H; i++)
                out[off + i] = (t->reveal >> i) & 1;
        off += H;
        if (!hint) {
            out[off + t->index] = 1;
            out[off + H + t->card] = 1;
        }
        off += H + CR;
        if (t->type == HB_PLAY) {
            out[off] = t->scored;
            out[off + 1] = t->info_token;
        }
    }

    /* card knowledge: seat o's hand, then the partner's; per slot plausible cards, hinted
     * colour, hinted rank */
    off = d->knowledge;
    const int per_card = CR + C + R;
    for (int k = 0; k < 2; k++) {
        const int p = k == 0 ? o : q;
        for (int i = 0; i < v->size[p]; i++) {
            const hb_knowledge *kn = &t->know[p][i];
            uint8_t *b = out + off + i * per_card;
            for (int c = 0; c < C; c++)
                if ((kn->colours >> c) & 1)
                    for (int r = 0; r < R; r++)
                        b[c * R + r] = (kn->ranks >> r) & 1;
            if (kn->colour >= 0)
                b[CR + kn->colour] = 1;
            if (kn->rank >= 0)
                b[CR + C + kn->rank] = 1;
        }
        off += H * per_card;
    }
}

/* Both seats of every game, after hb_reset or hb_apply. acting: [N]; perm_id: [N, 2] row of
 * each seat's permutation. Out: obs [N, 2, D] (0/1), legal and legal_keep [N, 2, A] (the same
 * mask twice: the caller's and the env's own copy), aux [N, 2, H] (0 playable, 1 already
 * played, 2 other or no card), aux_mask [N, 2, H] (the slot holds a card). Returns 0, or
 * -(g + 1) if game g's perm_id is out of range. */
int hb_observe(hb_env *e, const int8_t *acting, const int64_t *perm_id, uint8_t *obs,
               uint8_t *legal, uint8_t *legal_keep, int8_t *aux, uint8_t *aux_mask)
{
    const hb_dims *d = &e->d;
    const int N = d->num_games, D = d->dim, H = d->hand_size, R = d->ranks;
    const int M = d->num_moves, A = M + 1;
    const int32_t *play_uid = e->uid_table, *discard_uid = play_uid + H;
    const int32_t *colour_uid = discard_uid + H, *rank_uid = colour_uid + d->colors;
    uint8_t *bits = e->bits, *lt = e->legal_true;
    hb_view v;

    for (int g = 0; g < N; g++) {
        hb_read(e, g, &v);
        for (int s = 0; s < 2; s++) {
            int8_t *a = aux + ((size_t)g * 2 + s) * H;
            uint8_t *am = aux_mask + ((size_t)g * 2 + s) * H;
            for (int i = 0; i < H; i++) {
                am[i] = i < v.size[s];
                if (i >= v.size[s]) {
                    a[i] = 2;
                } else {
                    int k = v.card[s][i], r = k % R, lv = v.level[k / R];
                    a[i] = (int8_t)(r == lv ? 0 : r < lv ? 1 : 2);
                }
            }
        }

        /* Legal moves of the acting seat in the true frame; the other seat has only the no-op. */
        const int me = acting[g];
        memset(lt, 0, 2 * (size_t)A);
        uint8_t *mine = lt + me * A;
        for (int i = 0; i < v.size[me]; i++) {
            mine[play_uid[i]] = 1;
            mine[discard_uid[i]] = v.info < d->max_info;
        }
        if (v.info > 0)
            for (int i = 0; i < v.size[1 - me]; i++) {
                mine[colour_uid[v.card[1 - me][i] / R]] = 1;
                mine[rank_uid[v.card[1 - me][i] % R]] = 1;
            }
        lt[(1 - me) * A + M] = 1;

        /* Each seat's encoding, into its own colour frame. */
        for (int s = 0; s < 2; s++) {
            size_t row = (size_t)g * 2 + s;
            int64_t p = perm_id[row];
            if (p < 0 || p >= d->num_perms)
                return -(g + 1);
            uint8_t *o = obs + row * D;
            uint8_t *l = legal + row * A, *lk = legal_keep + row * A;
            if (p == 0) {
                hb_encode(e, g, &v, s, o);
                memcpy(l, lt + s * A, (size_t)A);
            } else {
                uint8_t *src = bits + s * D;
                hb_encode(e, g, &v, s, src);
                const int32_t *os = e->obs_src + (size_t)p * D;
                const int32_t *as = e->act_src + (size_t)p * A;
                for (int j = 0; j < D; j++)
                    o[j] = src[os[j]];
                for (int j = 0; j < A; j++)
                    l[j] = lt[s * A + as[j]];
            }
            memcpy(lk, l, (size_t)A);
            if (d->hide_last_action)
                memset(o + d->last_action, 0, (size_t)(d->last_action_stop - d->last_action));
        }
    }
    return 0;
}
